apiVersion: v1
kind: Service
metadata:
  name: maptile
  labels:
    app.kubernetes.io/name: maptile
spec:
  selector:
    app.kubernetes.io/name: maptile
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: http
      port: 8081
      targetPort: http
      appProtocol: http
    - name: flight
      port: 50052
      targetPort: flight
      appProtocol: kubernetes.io/h2c
---
# Headless: one DNS record per ready replica, for gRPC clients that balance per call
# (target dns:///maptile-headless:50051 with the round_robin policy); a ClusterIP balances connections.
apiVersion: v1
kind: Service
metadata:
  name: maptile-headless
  labels:
    app.kubernetes.io/name: maptile
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: maptile
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
