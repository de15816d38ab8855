apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: maptile
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: maptile
