# Everything heatcorr runs in; the other files name this namespace.
apiVersion: v1
kind: Namespace
metadata:
  name: heatcorr
  labels:
    app.kubernetes.io/name: heatcorr
    # the pods meet the "restricted" Pod Security Standard; enforce it so a change that breaks it is refused
    pod-security.kubernetes.io/enforce: restricted
