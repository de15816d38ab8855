# The map builder's job queue: NATS JetStream, 3 nodes as a StatefulSet with file storage on one
# PersistentVolumeClaim each, a client Service, a headless Service for the cluster routes and a
# PodDisruptionBudget that keeps a quorum (2 of 3) through node drains. Included by deploy/base.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - statefulset.yaml
  - service.yaml
  - pdb.yaml
configMapGenerator:
  - name: nats-config
    files:
      - nats.conf
