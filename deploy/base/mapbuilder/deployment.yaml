# Builder workers: any worker accepts a submission (gRPC through the Service, or Zenoh) into the shared
# job directory (PVC priormap-jobs); every worker claims pending jobs from it by an atomic rename, so a
# job runs on exactly one worker, and renews a lease while it runs. A worker that dies loses its lease
# and the job is retried elsewhere; layers become visible only through the map-tile commit, so a dead
# worker leaves only unreferenced layers, which map-tile garbage collection removes.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mapbuilder
  labels:
    app.kubernetes.io/name: mapbuilder
    app.kubernetes.io/component: map-builder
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
      app.kubernetes.io/name: mapbuilder
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mapbuilder
        app.kubernetes.io/component: map-builder
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      # on SIGTERM a worker hands its running job back to pending/ (another worker resumes it)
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
            # the durable job queue every worker claims from (atomic renames in one shared directory)
            - name: PRIORMAP_MAPBUILDER_JOBS_DIR
              value: /var/lib/priormap/jobs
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
            - name: jobs
              mountPath: /var/lib/priormap/jobs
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
        - name: jobs
          persistentVolumeClaim:
            claimName: priormap-jobs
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
