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
  replicas: 0
---
# No builder runs while the queue is empty; the API replica takes submissions meanwhile.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: mapbuilder
spec:
  minReplicaCount: 0
  maxReplicaCount: 2
  triggers:
    - type: nats-jetstream
      metadata:
        natsServerMonitoringEndpoint: nats-headless.priormap-dev.svc.cluster.local:8222
        account: $G
        stream: PRIORMAP_MAPBUILDER_JOBS
        consumer: builders
        lagThreshold: "1"
        activationLagThreshold: "0"
        useHttps: "false"
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder-api
spec:
  replicas: 1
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
