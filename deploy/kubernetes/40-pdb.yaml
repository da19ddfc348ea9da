# Voluntary disruptions (node drains, cluster upgrades) take down one replica at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: heatcorr
  namespace: heatcorr
  labels:
    app.kubernetes.io/name: heatcorr
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: heatcorr
      app.kubernetes.io/component: server
