apiVersion: v1
kind: Service
metadata:
  name: zenoh-router
  labels:
    app.kubernetes.io/name: zenoh-router
spec:
  selector:
    app.kubernetes.io/name: zenoh-router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
