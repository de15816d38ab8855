apiVersion: apps/v1
kind: Deployment
metadata:
  name: maptile
spec:
  template:
    spec:
      containers:
        - name: maptile
          env:
            - name: ZENOH_CONFIG  # Zenoh's own variable: the map-tile service has no setting for the file
              value: /etc/priormap/zenoh/client.json5
            - name: PRIORMAP_MAPTILE_ZENOH_CONNECT
              value: '["tls/zenoh-router:7447"]'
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
