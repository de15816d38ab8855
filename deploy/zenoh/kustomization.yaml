# The Zenoh router: one Deployment, its Service and the router config (router.json5, the same file
# docker-compose.yml mounts). Included by deploy/base; see deploy/README.md for more than one router.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
configMapGenerator:
  - name: zenoh-router
    files:
      - router.json5
