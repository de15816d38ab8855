# TLS override: gRPC over TLS on every service (and between them), Zenoh over mutual TLS between every
# service and the router. Files in deploy/components/tls/ (shared with Kubernetes).
#
#   deploy/components/tls/make-dev-certs.sh ./tls    # or certificates of your own CA: ca.crt, tls.crt, tls.key
#   PRIORMAP_TLS_DIR=./tls docker compose -f docker-compose.yml -f docker-compose.tls.yml up -d
#
# The certificate must name every service it is used by (maptile, perception, mapbuilder, zenoh).
# The REST ports stay plaintext: terminate TLS for them in a proxy (see docs/security.md).
x-tls-mount: &tls-mount
  type: bind
  source: ${PRIORMAP_TLS_DIR:?set PRIORMAP_TLS_DIR (a directory with ca.crt, tls.crt and tls.key)}
  target: /etc/priormap/tls
  read_only: true

x-zenoh-client: &zenoh-client
  - source: zenoh-client-tls
    target: /etc/priormap/zenoh-client.json5

services:
  zenoh:
    command: ["-c", "/etc/zenoh/router-tls.json5"]
    configs:
      - source: zenoh-router-tls
        target: /etc/zenoh/router-tls.json5
    volumes:
      - *tls-mount

  maptile:
    environment:
      PRIORMAP_MAPTILE_GRPC_TLS_CERT_FILE: /etc/priormap/tls/tls.crt
      PRIORMAP_MAPTILE_GRPC_TLS_KEY_FILE: /etc/priormap/tls/tls.key
      PRIORMAP_MAPTILE_ZENOH_CONFIG_FILE: /etc/priormap/zenoh-client.json5
      PRIORMAP_MAPTILE_ZENOH_CONNECT: '["tls/zenoh:7447"]'
    configs: *zenoh-client
    volumes:
      - *tls-mount
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; c = grpc.ssl_channel_credentials(open('/etc/priormap/tls/ca.crt', 'rb').read()); r = g.HealthStub(grpc.secure_channel('127.0.0.1:50051', c, options=[('grpc.ssl_target_name_override', 'maptile')])).Check(h.HealthCheckRequest(service=''), timeout=3); sys.exit(0 if r.status == h.HealthCheckResponse.SERVING else 1)"

  perception:
    environment:
      PRIORMAP_PERCEPTION_GRPC_TLS_CERT_FILE: /etc/priormap/tls/tls.crt
      PRIORMAP_PERCEPTION_GRPC_TLS_KEY_FILE: /etc/priormap/tls/tls.key
      PRIORMAP_PERCEPTION_MAPTILE_TLS_CA_FILE: /etc/priormap/tls/ca.crt
      PRIORMAP_PERCEPTION_ZENOH_CONFIG_FILE: /etc/priormap/zenoh-client.json5
      PRIORMAP_PERCEPTION_ZENOH_CONNECT: '["tls/zenoh:7447"]'
    configs: *zenoh-client
    volumes:
      - *tls-mount
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; c = grpc.ssl_channel_credentials(open('/etc/priormap/tls/ca.crt', 'rb').read()); r = g.HealthStub(grpc.secure_channel('127.0.0.1:50061', c, options=[('grpc.ssl_target_name_override', 'perception')])).Check(h.HealthCheckRequest(service=''), timeout=3); sys.exit(0 if r.status == h.HealthCheckResponse.SERVING else 1)"

  mapbuilder:
    environment:
      PRIORMAP_MAPBUILDER_GRPC_TLS_CERT_FILE: /etc/priormap/tls/tls.crt
      PRIORMAP_MAPBUILDER_GRPC_TLS_KEY_FILE: /etc/priormap/tls/tls.key
      PRIORMAP_MAPBUILDER_MAPTILE_TLS_CA_FILE: /etc/priormap/tls/ca.crt
      PRIORMAP_MAPBUILDER_ZENOH_CONFIG_FILE: /etc/priormap/zenoh-client.json5
      PRIORMAP_MAPBUILDER_ZENOH_CONNECT: '["tls/zenoh:7447"]'
    configs: *zenoh-client
    volumes:
      - *tls-mount
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; c = grpc.ssl_channel_credentials(open('/etc/priormap/tls/ca.crt', 'rb').read()); r = g.HealthStub(grpc.secure_channel('127.0.0.1:50053', c, options=[('grpc.ssl_target_name_override', 'mapbuilder')])).Check(h.HealthCheckRequest(service=''), timeout=3); sys.exit(0 if r.status == h.HealthCheckResponse.SERVING else 1)"

configs:
  zenoh-router-tls:
    file: ./deploy/components/tls/router.json5
  zenoh-client-tls:
    file: ./deploy/components/tls/client.json5
