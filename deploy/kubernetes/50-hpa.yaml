# Scales the replicas on CPU use (the work is CPU-bound), between 3 and 20. Needs the cluster's
# metrics-server. Each replica holds one PostgreSQL connection, so 20 replicas need 20 of them.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: heatcorr
  namespace: heatcorr
  labels:
    app.kubernetes.io/name: heatcorr
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: heatcorr
  minReplicas: 3
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          # of the 1-CPU request: scale out before the replicas reach their 2-CPU limit
          averageUtilization: 70
  behavior:
    scaleDown:
      # a replica going away drops its caches (shapes, features); do not flap
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
