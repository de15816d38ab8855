# TLS for gRPC (every service, and their clients of map-tile) and mutual TLS for Zenoh (every service and
# the router).
# Add it to an overlay:
#
#   components:
#     - ../../components/tls
#
# and create the Secret `priormap-tls` with keys ca.crt, tls.crt and tls.key (a cert-manager Certificate
# writes exactly these), e.g. from deploy/components/tls/make-dev-certs.sh:
#
#   kubectl -n priormap create secret generic priormap-tls \
#       --from-file=ca.crt=DIR/ca.crt --from-file=tls.crt=DIR/tls.crt --from-file=tls.key=DIR/tls.key
#
# The certificate must name maptile, perception, mapbuilder and zenoh-router (probes and clients check
# it). The REST ports stay plaintext: terminate TLS for them at the ingress (docs/security.md).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
configMapGenerator:
  - name: zenoh-router
    behavior: replace
    files:
      - router.json5
  - name: zenoh-client-tls
    files:
      - client.json5
patches:
  - path: zenoh-router.yaml
  - path: maptile.yaml
  - path: perception.yaml
  - path: mapbuilder.yaml
  - path: mapbuilder-api.yaml
