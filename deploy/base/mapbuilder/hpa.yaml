# Plain CPU-based autoscaling (no KEDA): reconstruction and feature extraction keep the worker's CPUs
# busy while a job runs, so utilisation follows the number of busy workers. Every new replica needs a
# GPU; maxReplicas is the number of GPUs the builders may take.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mapbuilder
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: mapbuilder
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 60
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 60
    scaleDown:
      # scale-down picks any pod, busy or not; wait long enough for a typical job to end
      stabilizationWindowSeconds: 1800
      policies:
        - type: Pods
          value: 1
          periodSeconds: 600
