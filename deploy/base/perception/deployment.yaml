# One replica per GPU. Each replica keeps per-vehicle stream state (the temporal instance bank) in
# memory, so a vehicle's stream must stay on one replica: gRPC streams and ClientIP affinity on the
# Service do that; a replica that goes away costs its vehicles a few frames of warm-up, nothing else.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: perception
  labels:
    app.kubernetes.io/name: perception
    app.kubernetes.io/component: perception
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # GPUs are the scarce resource: replace in place rather than ask for a spare GPU
      maxSurge: 0
      maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: perception
  template:
    metadata:
      labels:
        app.kubernetes.io/name: perception
        app.kubernetes.io/component: perception
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8082"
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
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: perception
      containers:
        - name: perception
          image: priormap/perception
          imagePullPolicy: IfNotPresent
          args:
            - priormap
            - serve
            - perception
            - --checkpoint
            - /models/perception.pt
            - --maptile
            - maptile:50051
          env:
            - name: PRIORMAP_PERCEPTION_GRPC_HOST
              value: 0.0.0.0
            - name: PRIORMAP_PERCEPTION_GRPC_PORT
              value: "50061"
            - name: PRIORMAP_PERCEPTION_HTTP_HOST
              value: 0.0.0.0
            - name: PRIORMAP_PERCEPTION_HTTP_PORT
              value: "8082"
            - name: PRIORMAP_PERCEPTION_DEVICE
              value: cuda
            - name: PRIORMAP_PERCEPTION_MAPTILE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: read-token
            - name: PRIORMAP_PERCEPTION_TOKEN
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: inference-token
            - name: PRIORMAP_PERCEPTION_EVENT_TOKEN  # drops tile events the map-tile service did not sign
              valueFrom:
                secretKeyRef:
                  name: priormap-tokens
                  key: event-token
            - name: PRIORMAP_PERCEPTION_ZENOH_MODE
              value: client
            - name: PRIORMAP_PERCEPTION_ZENOH_CONNECT
              value: '["tcp/zenoh-router:7447"]'
          ports:
            - name: grpc
              containerPort: 50061
              protocol: TCP
            - name: http
              containerPort: 8082
              protocol: TCP
          startupProbe:
            # loading the checkpoint onto the GPU
            grpc:
              port: 50061
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50061
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50061
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "6"
              memory: 16Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
            - name: shm
              mountPath: /dev/shm
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: priormap-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 2Gi
