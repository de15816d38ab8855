# Builder API replicas (no GPU, `--no-worker`): take submissions over gRPC (the mapbuilder Service) and
# Zenoh into the JetStream queue and answer GetJob/ListJobs/CancelJob from its KV bucket, so submissions
# are accepted while KEDA has scaled the GPU workers to zero. They read the drives only to check that a
# submitted log_dir exists under the data roots.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder-api
  labels:
    app.kubernetes.io/name: mapbuilder-api
    app.kubernetes.io/component: map-builder-api
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 0
      maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: mapbuilder-api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mapbuilder-api
        app.kubernetes.io/component: map-builder-api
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
      containers:
        - name: mapbuilder
          image: priormap/mapbuilder-cpu
          imagePullPolicy: IfNotPresent
          args: ["priormap", "serve", "mapbuilder", "--no-worker"]
          env:
            - name: PRIORMAP_MAPBUILDER_MAPTILE_TARGET
              value: maptile:50051
            - name: PRIORMAP_MAPBUILDER_MAPTILE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: write-token
            - name: PRIORMAP_MAPBUILDER_SUBMIT_TOKEN
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: write-token
            - name: PRIORMAP_MAPBUILDER_READ_TOKEN
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: read-token
            # the durable job queue every worker pulls from: the 3-node JetStream cluster, 3 replicas
            - name: PRIORMAP_MAPBUILDER_NATS_URL
              value: nats://nats:4222
            - name: PRIORMAP_MAPBUILDER_NATS_REPLICAS
              value: "3"
            - name: PRIORMAP_MAPBUILDER_GRPC_HOST
              value: 0.0.0.0
            - name: PRIORMAP_MAPBUILDER_GRPC_PORT
              value: "50053"
            - name: PRIORMAP_MAPBUILDER_DEVICE
              value: cpu
            - name: PRIORMAP_MAPBUILDER_DATA_ROOTS
              value: '["/data/drives"]'
            - name: PRIORMAP_MAPBUILDER_PCA_DIR
              value: /models/pca
            - name: PRIORMAP_MAPBUILDER_ZENOH_MODE
              value: client
            - name: PRIORMAP_MAPBUILDER_ZENOH_CONNECT
              value: '["tcp/zenoh-router:7447"]'
          ports:
            - name: grpc
              containerPort: 50053
              protocol: TCP
          startupProbe:
            grpc:
              port: 50053
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50053
            periodSeconds: 10
            failureThreshold: 3
          livenessProbe:
            grpc:
              port: 50053
            periodSeconds: 30
            timeoutSeconds: 10
            failureThreshold: 5
          resources:
            requests:
              cpu: 250m
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: drives
              mountPath: /data/drives
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: drives
          persistentVolumeClaim:
            claimName: priormap-drives
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: mapbuilder-api
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: mapbuilder-api
