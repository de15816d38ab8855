# Development: one of each, no GPUs (CPU images), an in-cluster SeaweedFS for the map, and example
# Secrets generated from placeholder literals. Never use these values anywhere real.
#   kubectl kustomize deploy/overlays/dev | kubectl apply -f -
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: priormap-dev
labels:
  - pairs:
      app.kubernetes.io/part-of: priormap
    includeSelectors: false
resources:
  - namespace.yaml
  - ../../base
  - seaweedfs.yaml
images:
  - name: priormap/maptile
    newTag: dev
  - name: priormap/perception
    newTag: dev
  - name: priormap/mapbuilder
    newTag: dev
  - name: priormap/mapbuilder-cpu
    newName: priormap/mapbuilder
    newTag: dev
configMapGenerator:
  - name: priormap-storage
    behavior: merge
    literals:
      - store-url=s3://priormap/map.zarr
      - s3-endpoint-url=http://seaweedfs:8333
secretGenerator:
  # EXAMPLE ONLY: placeholder values so that the dev stack starts; prod creates its Secrets out of band.
  - name: priormap-tokens
    literals:
      - write-token=dev-write-token-not-a-secret
      - read-token=dev-read-token-not-a-secret
      - inference-token=dev-inference-token-not-a-secret
      - event-token=dev-event-token-not-a-secret
  - name: priormap-s3
    literals:
      - access-key=dev-access-key
      - secret-key=dev-secret-key-not-a-secret
patches:
  - path: patches/cpu-only.yaml
  - path: patches/small.yaml
