# No GPUs in dev: drop the GPU requests and run the models on the CPU (CPU images, see `images`).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: perception
spec:
  template:
    spec:
      containers:
        - name: perception
          env:
            - name: PRIORMAP_PERCEPTION_DEVICE
              value: cpu
          resources:
            requests:
              cpu: "1"
              memory: 4Gi
              nvidia.com/gpu: null
            limits:
              cpu: "4"
              memory: 8Gi
              nvidia.com/gpu: null
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder
spec:
  template:
    spec:
      containers:
        - name: mapbuilder
          env:
            - name: PRIORMAP_MAPBUILDER_DEVICE
              value: cpu
          resources:
            requests:
              cpu: "1"
              memory: 4Gi
              nvidia.com/gpu: null
            limits:
              cpu: "4"
              memory: 12Gi
              nvidia.com/gpu: null
