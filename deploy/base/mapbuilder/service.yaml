apiVersion: v1
kind: Service
metadata:
  name: mapbuilder
  labels:
    app.kubernetes.io/name: mapbuilder
spec:
  selector:
    app.kubernetes.io/name: mapbuilder
  ports:
    - name: grpc
      port: 50053
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
