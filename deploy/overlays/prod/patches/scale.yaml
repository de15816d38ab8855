apiVersion: apps/v1
kind: Deployment
metadata:
  name: maptile
spec:
  replicas: 4
  template:
    spec:
      containers:
        - name: maptile
          imagePullPolicy: Always
          env:
            # half of the memory limit below
            - name: PRIORMAP_MAPTILE_CACHE_BYTES
              value: "2147483648"
          resources:
            requests:
              cpu: "1"
              memory: 3Gi
            limits:
              cpu: "4"
              memory: 4Gi
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: maptile
spec:
  minReplicas: 4
  maxReplicas: 24
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: perception
spec:
  replicas: 4
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder
spec:
  replicas: 1
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: mapbuilder
spec:
  minReplicaCount: 1
  maxReplicaCount: 16
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder-api
spec:
  replicas: 2
