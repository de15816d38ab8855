apiVersion: v1
kind: Service
metadata:
  name: mapbuilder
  labels:
    app.kubernetes.io/name: mapbuilder
spec:
  # submissions and queries go to the API replicas, which are up while the workers are scaled to zero
  selector:
    app.kubernetes.io/name: mapbuilder-api
  ports:
    - name: grpc
      port: 50053
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
