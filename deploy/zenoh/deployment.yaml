apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh-router
  labels:
    app.kubernetes.io/name: zenoh-router
    app.kubernetes.io/component: zenoh-router
spec:
  # One router: clients of two routers only reach each other when the routers are connected, which a
  # Deployment behind one Service does not arrange (deploy/README.md, "Zenoh routers").
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: zenoh-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: zenoh-router
        app.kubernetes.io/component: zenoh-router
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          args: ["-c", "/etc/zenoh/router.json5"]
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
            - name: admin
              containerPort: 8000
              protocol: TCP
          readinessProbe:
            httpGet:
              path: /@/*/router
              port: admin
            periodSeconds: 10
          livenessProbe:
            tcpSocket:
              port: zenoh
            initialDelaySeconds: 5
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/zenoh
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: zenoh-router
