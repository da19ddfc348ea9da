# One address for all ready replicas (inside the cluster: http://heatcorr.heatcorr.svc). Put an
# Ingress or a Gateway in front to reach it from outside; uploads may be up to 64 MiB.
apiVersion: v1
kind: Service
metadata:
  name: heatcorr
  namespace: heatcorr
  labels:
    app.kubernetes.io/name: heatcorr
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: heatcorr
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
