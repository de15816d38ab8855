# Builder workers (GPU): every worker pulls jobs from one durable consumer of the JetStream work queue
# (deploy/nats), so a job runs on one worker at a time, and renews its lease (the consumer's ack wait)
# with in-progress acks while it runs. A worker that dies stops acking and the job is delivered to
# another; layers become visible only through the map-tile commit, so a dead worker leaves only
# unreferenced layers, which map-tile garbage collection removes. KEDA scales the workers on the
# consumer's pending count (scaledobject.yaml); submissions and queries go to mapbuilder-api (api.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder
  labels:
    app.kubernetes.io/name: mapbuilder
    app.kubernetes.io/component: map-builder
spec:
  replicas: 1  # KEDA sets the count (scaledobject.yaml)
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 0
      maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: mapbuilder
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mapbuilder
        app.kubernetes.io/component: map-builder
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      # on SIGTERM (scale-down, rolling update) a worker queues its running job again at its next chunk
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: mapbuilder
          image: priormap/mapbuilder
          imagePullPolicy: IfNotPresent
          args: ["priormap", "serve", "mapbuilder"]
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
              value: cuda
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
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "8"
              memory: 32Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: drives
              mountPath: /data/drives
              readOnly: true
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
            - name: shm
              mountPath: /dev/shm
      volumes:
        - name: drives
          persistentVolumeClaim:
            claimName: priormap-drives
            readOnly: true
        - name: models
          persistentVolumeClaim:
            claimName: priormap-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 20Gi
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 4Gi
