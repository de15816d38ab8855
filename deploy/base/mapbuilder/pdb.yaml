apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: mapbuilder
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: mapbuilder
