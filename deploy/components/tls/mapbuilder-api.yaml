apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder-api
spec:
  template:
    spec:
      containers:
        - name: mapbuilder
          env:
            - name: PRIORMAP_MAPBUILDER_GRPC_TLS_CERT_FILE
              value: /etc/priormap/tls/tls.crt
            - name: PRIORMAP_MAPBUILDER_GRPC_TLS_KEY_FILE
              value: /etc/priormap/tls/tls.key
            - name: PRIORMAP_MAPBUILDER_MAPTILE_TLS_CA_FILE
              value: /etc/priormap/tls/ca.crt
            - name: PRIORMAP_MAPBUILDER_ZENOH_CONFIG_FILE
              value: /etc/priormap/zenoh/client.json5
            - name: PRIORMAP_MAPBUILDER_ZENOH_CONNECT
              value: '["tls/zenoh-router:7447"]'
          startupProbe:
            grpc: null  # kubelet's gRPC probe speaks no TLS: the same health check, over TLS
            exec:
              command: ["python", "-c", "import sys, grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; c = grpc.ssl_channel_credentials(open('/etc/priormap/tls/ca.crt', 'rb').read()); r = g.HealthStub(grpc.secure_channel('127.0.0.1:50053', c, options=[('grpc.ssl_target_name_override', 'mapbuilder')])).Check(h.HealthCheckRequest(service=''), timeout=3); sys.exit(0 if r.status == h.HealthCheckResponse.SERVING else 1)"]
          readinessProbe:
            grpc: null  # kubelet's gRPC probe speaks no TLS: the same health check, over TLS
            exec:
              command: ["python", "-c", "import sys, grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; c = grpc.ssl_channel_credentials(open('/etc/priormap/tls/ca.crt', 'rb').read()); r = g.HealthStub(grpc.secure_channel('127.0.0.1:50053', c, options=[('grpc.ssl_target_name_override', 'mapbuilder')])).Check(h.HealthCheckRequest(service=''), timeout=3); sys.exit(0 if r.status == h.HealthCheckResponse.SERVING else 1)"]
          livenessProbe:
            grpc: null  # kubelet's gRPC probe speaks no TLS: the same health check, over TLS
            exec:
              command: ["python", "-c", "import sys, grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; c = grpc.ssl_channel_credentials(open('/etc/priormap/tls/ca.crt', 'rb').read()); r = g.HealthStub(grpc.secure_channel('127.0.0.1:50053', c, options=[('grpc.ssl_target_name_override', 'mapbuilder')])).Check(h.HealthCheckRequest(service=''), timeout=3); sys.exit(0 if r.status == h.HealthCheckResponse.SERVING else 1)"]
          volumeMounts:
            - name: tls
              mountPath: /etc/priormap/tls
              readOnly: true
            - name: zenoh-client
              mountPath: /etc/priormap/zenoh
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: priormap-tls
            defaultMode: 0444
        - name: zenoh-client
          configMap:
            name: zenoh-client-tls
