# The GPU workers scale on the job queue, not on CPU load: KEDA's nats-jetstream scaler reads the
# consumer's pending count from the NATS monitoring endpoint and aims at `lagThreshold` pending jobs per
# worker. The endpoint must name the namespace (KEDA runs in its own); overlays other than prod patch it.
# maxReplicaCount is the number of GPUs the builders may take. Scale-down stops a busy worker too: on
# SIGTERM it queues its job again and another worker takes it.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: mapbuilder
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: mapbuilder
  minReplicaCount: 1
  maxReplicaCount: 8
  pollingInterval: 15
  cooldownPeriod: 600
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:
          stabilizationWindowSeconds: 600
          policies:
            - type: Pods
              value: 1
              periodSeconds: 300
  triggers:
    - type: nats-jetstream
      metadata:
        natsServerMonitoringEndpoint: nats-headless.priormap.svc.cluster.local:8222
        account: $G
        stream: PRIORMAP_MAPBUILDER_JOBS
        consumer: builders
        lagThreshold: "1"
        activationLagThreshold: "0"
        useHttps: "false"
