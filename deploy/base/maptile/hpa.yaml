apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: maptile
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: maptile
  minReplicas: 3
  maxReplicas: 12
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # a new replica starts with a cold layer cache; do not flap
      stabilizationWindowSeconds: 300
