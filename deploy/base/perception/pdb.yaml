apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: perception
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: perception
