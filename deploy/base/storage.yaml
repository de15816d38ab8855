# Shared volumes, ReadWriteMany (NFS, EFS, CephFS, Filestore, ...); the dev overlay uses ReadWriteOnce
# on one node. models and drives: filled by a loader, mounted read-only by the services. The builders'
# job queue is NATS JetStream (deploy/nats), with a volume per NATS node, not a shared volume.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: priormap-models
  labels:
    app.kubernetes.io/component: models
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: priormap-drives
  labels:
    app.kubernetes.io/component: drives
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 2Ti
