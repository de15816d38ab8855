# Shared read-only inputs. ReadWriteMany so that a loader can fill them while the services mount them
# read-only (NFS, EFS, CephFS, Filestore, ...); the dev overlay uses ReadWriteOnce on one node.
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
