# Stateless replicas over one S3 prefix: the commit protocol (one atomic manifest put per traversal)
# needs no lock and no leader; replicas see each other's commits from Zenoh events and the periodic
# catalog reload (PRIORMAP_MAPTILE_REFRESH_INTERVAL_S).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: maptile
  labels:
    app.kubernetes.io/name: maptile
    app.kubernetes.io/component: map-tile
spec:
  replicas: 3
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: maptile
  template:
    metadata:
      labels:
        app.kubernetes.io/name: maptile
        app.kubernetes.io/component: map-tile
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8081"
        prometheus.io/path: /metrics
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: maptile
      containers:
        - name: maptile
          image: priormap/maptile
          imagePullPolicy: IfNotPresent
          env:
            - name: PRIORMAP_MAPTILE_STORE
              valueFrom:
                configMapKeyRef:
                  name: priormap-storage
                  key: store-url
            - name: PRIORMAP_MAPTILE_S3_ENDPOINT_URL
              valueFrom:
                configMapKeyRef:
                  name: priormap-storage
                  key: s3-endpoint-url
            - name: PRIORMAP_MAPTILE_S3_REGION
              valueFrom:
                configMapKeyRef:
                  name: priormap-storage
                  key: s3-region
            - name: PRIORMAP_MAPTILE_S3_ACCESS_KEY
              valueFrom:
                secretKeyRef:
                  name: priormap-s3
                  key: access-key
            - name: PRIORMAP_MAPTILE_S3_SECRET_KEY
              valueFrom:
                secretKeyRef:
                  name: priormap-s3
                  key: secret-key
            - name: PRIORMAP_MAPTILE_WRITE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: write-token
            - name: PRIORMAP_MAPTILE_READ_TOKEN
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: read-token
            - name: PRIORMAP_MAPTILE_EVENT_TOKEN  # HMAC key of tile-updated events (signed, verified)
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: event-token
            - name: PRIORMAP_MAPTILE_GRPC_HOST
              value: 0.0.0.0
            - name: PRIORMAP_MAPTILE_GRPC_PORT
              value: "50051"
            - name: PRIORMAP_MAPTILE_HTTP_HOST
              value: 0.0.0.0
            - name: PRIORMAP_MAPTILE_HTTP_PORT
              value: "8081"
            # Arrow Flight: the bulk patch path beside gRPC (same TLS and read token)
            - name: PRIORMAP_MAPTILE_FLIGHT_ENABLED
              value: "true"
            - name: PRIORMAP_MAPTILE_FLIGHT_HOST
              value: 0.0.0.0
            - name: PRIORMAP_MAPTILE_FLIGHT_PORT
              value: "50052"
            - name: PRIORMAP_MAPTILE_ZENOH_MODE
              value: client
            - name: PRIORMAP_MAPTILE_ZENOH_CONNECT
              value: '["tcp/zenoh-router:7447"]'
            - name: PRIORMAP_MAPTILE_ZENOH_MULTICAST_SCOUTING
              value: "false"
            # about half of the memory limit: decoded layers, the rest is streams and the catalog
            - name: PRIORMAP_MAPTILE_CACHE_BYTES
              value: "1073741824"
            - name: PRIORMAP_MAPTILE_REFRESH_INTERVAL_S
              value: "10"
            - name: PRIORMAP_MAPTILE_GRACE_S
              value: "10"
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: http
              containerPort: 8081
              protocol: TCP
            - name: flight
              containerPort: 50052
              protocol: TCP
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          lifecycle:
            preStop:
              # let endpoints drop this pod before SIGTERM starts the graceful stop
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: 500m
              memory: 1536Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
