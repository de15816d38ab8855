# Production: several map-tile replicas over the S3 map, GPU perception and builder workers.
#   kubectl kustomize deploy/overlays/prod
#
# The Secrets are NOT generated here. Create them before applying (or sync them from a secret manager):
#   kubectl -n priormap create secret generic priormap-tokens \
#       --from-literal=write-token=... --from-literal=read-token=... \
#       --from-literal=inference-token=... --from-literal=event-token=...
#   kubectl -n priormap create secret generic priormap-s3 \
#       --from-literal=access-key=... --from-literal=secret-key=...
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: priormap
labels:
  - pairs:
      app.kubernetes.io/part-of: priormap
    includeSelectors: false
resources:
  - namespace.yaml
  - ../../base
images:
  # CI sets the tags of the release (kustomize edit set image priormap/maptile=...:<tag>).
  - name: priormap/maptile
    newTag: 0.1.0
  - name: priormap/perception
    newTag: 0.1.0-cuda
  - name: priormap/mapbuilder
    newTag: 0.1.0-cuda
  - name: priormap/mapbuilder-cpu
    newName: priormap/mapbuilder
    newTag: 0.1.0
configMapGenerator:
  - name: priormap-storage
    behavior: merge
    literals:
      # AWS S3: no endpoint override; for another S3-compatible store set s3-endpoint-url
      - store-url=s3://priormap-prod/map.zarr
      - s3-endpoint-url=
      - s3-region=us-east-1
patches:
  - path: patches/scale.yaml
