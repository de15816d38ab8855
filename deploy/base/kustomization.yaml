# priormap on Kubernetes, environment-neutral. Render an overlay, not this directory:
#   kubectl kustomize deploy/overlays/prod
#
# Needs KEDA in the cluster (the builders scale on the job queue's pending count, mapbuilder/scaledobject.yaml).
#
# Expects, from the overlay or out of band:
#   Secret priormap-tokens  keys write-token, read-token, inference-token, event-token
#   Secret priormap-s3      keys access-key, secret-key
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: priormap
    includeSelectors: false
resources:
  - ../zenoh
  - ../nats
  - storage.yaml
  - maptile/deployment.yaml
  - maptile/service.yaml
  - maptile/hpa.yaml
  - maptile/pdb.yaml
  - perception/deployment.yaml
  - perception/service.yaml
  - perception/pdb.yaml
  - mapbuilder/deployment.yaml
  - mapbuilder/api.yaml
  - mapbuilder/service.yaml
  - mapbuilder/scaledobject.yaml
  - mapbuilder/pdb.yaml
configMapGenerator:
  # Where the map lives; overlays merge their own values.
  - name: priormap-storage
    literals:
      - store-url=s3://priormap/map.zarr
      - s3-endpoint-url=
      - s3-region=us-east-1
images:
  - name: priormap/maptile
    newTag: dev
  - name: priormap/perception
    newTag: dev-cuda
  - name: priormap/mapbuilder
    newTag: dev-cuda
  # the builders' API replicas need no GPU: the CPU image of the same build (overlays name it
  # priormap/mapbuilder:<tag without -cuda>)
  - name: priormap/mapbuilder-cpu
    newTag: dev
