apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh-router
spec:
  template:
    spec:
      containers:
        - name: zenohd
          volumeMounts:
            - name: tls
              mountPath: /etc/priormap/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: priormap-tls
            defaultMode: 0444
