# Shared volumes, ReadWriteMany (NFS, EFS, CephFS, Filestore, ...); the dev overlay uses ReadWriteOnce
# on one node. models and drives: filled by a loader, mounted read-only by the services. jobs: the
# builders' job queue, read-write by every worker; it needs atomic rename within a directory (any POSIX
# network filesystem; not an object-store FUSE mount).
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
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: priormap-jobs
  labels:
    app.kubernetes.io/component: jobs
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 5Gi
