apiVersion: v1
kind: Service
metadata:
  name: perception
  labels:
    app.kubernetes.io/name: perception
spec:
  selector:
    app.kubernetes.io/name: perception
  # per-vehicle stream state lives in one replica (REST callers: same source address, same replica)
  sessionAffinity: ClientIP
  sessionAffinityConfig:
    clientIP:
      timeoutSeconds: 3600
  ports:
    - name: grpc
      port: 50061
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: http
      port: 8082
      targetPort: http
      appProtocol: http
