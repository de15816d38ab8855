# GPU override: CUDA images and one GPU reserved per perception replica and per builder worker.
# Needs the NVIDIA Container Toolkit on the host.
#
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up -d --build
#
# Docker hands out GPUs by count, not by free device: two replicas that each reserve `count: 1` can get
# the same GPU. With several builder workers on a multi-GPU host, pin one worker per GPU with
# `device_ids` (e.g. a service per GPU) or set NVIDIA_VISIBLE_DEVICES per container; see deploy/README.md.
services:
  perception:
    build:
      target: cuda
    image: priormap/perception:${PRIORMAP_TAG:-dev}-cuda
    environment:
      PRIORMAP_PERCEPTION_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  mapbuilder:
    build:
      target: cuda
    image: priormap/mapbuilder:${PRIORMAP_TAG:-dev}-cuda
    environment:
      PRIORMAP_MAPBUILDER_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
