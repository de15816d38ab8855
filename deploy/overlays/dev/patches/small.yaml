# One replica of everything on a one-node cluster (kind, minikube, k3d).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: maptile
spec:
  replicas: 1
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: maptile
spec:
  minReplicas: 1
  maxReplicas: 2
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: perception
spec:
  replicas: 1
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder
spec:
  replicas: 1
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mapbuilder
spec:
  minReplicas: 1
  maxReplicas: 2
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: priormap-models
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: priormap-drives
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: priormap-jobs
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 1Gi
