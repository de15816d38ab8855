# syntax=docker/dockerfile:1
# Perception service image. Two targets from one file:
#   cpu  (default)  python:3.11-slim with the CPU torch wheel
#   cuda            an nvidia/cuda runtime base with a CUDA torch wheel
# Build from the repository root:
#   docker build -f services/perception/Dockerfile -t priormap/perception:dev .
#   docker build -f services/perception/Dockerfile --target cuda -t priormap/perception:dev-cuda .
# torch is installed first and on its own, pinned by TORCH_SPEC from TORCH_INDEX (or TORCH_CUDA_INDEX),
# so that no other requirement can pull a different build; everything else is pinned by constraints.txt.
# The CUDA target is defined first so that a plain build (the last stage) is the CPU image; BuildKit
# builds only the stages the chosen target needs.
ARG PYTHON_IMAGE=python:3.11-slim
ARG CUDA_IMAGE=nvidia/cuda:12.8.1-runtime-ubuntu24.04
ARG TORCH_SPEC=torch==2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_CUDA_INDEX=https://download.pytorch.org/whl/cu128
# spconv (the sparse map encoder) ships one wheel per CUDA version; the CPU wheel is `spconv`.
ARG SPCONV_SPEC=spconv==2.3.8
ARG SPCONV_CUDA_SPEC=spconv-cu126==2.3.8
ARG EXTRAS=model,data,maptile

# ---- CUDA: Python from the distribution of the CUDA base (Ubuntu 24.04: 3.12) ----
FROM ${CUDA_IMAGE} AS cuda-python
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv \
 && rm -rf /var/lib/apt/lists/*

FROM cuda-python AS build-cuda
ARG TORCH_SPEC
ARG TORCH_CUDA_INDEX
ARG SPCONV_CUDA_SPEC
ARG EXTRAS
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
RUN pip install --upgrade "pip>=24" \
 && pip install --index-url "${TORCH_CUDA_INDEX}" "${TORCH_SPEC}"
COPY constraints.txt pyproject.toml README.md ./
COPY core/ core/
COPY apps/ apps/
COPY clients/ clients/
COPY services/ services/
RUN pip install -c constraints.txt "${SPCONV_CUDA_SPEC}" ".[${EXTRAS}]"

FROM cuda-python AS cuda
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PRIORMAP_PERCEPTION_GRPC_HOST=0.0.0.0 \
    PRIORMAP_PERCEPTION_HTTP_HOST=0.0.0.0 \
    PRIORMAP_PERCEPTION_DEVICE=cuda
RUN groupadd --system --gid 10001 priormap \
 && useradd --system --uid 10001 --gid priormap --home-dir /home/priormap --create-home priormap
COPY --from=build-cuda /opt/venv /opt/venv
WORKDIR /home/priormap
USER 10001:10001
EXPOSE 50061 8082
STOPSIGNAL SIGTERM
CMD ["priormap", "serve", "perception", "--checkpoint", "/models/perception.pt", "--maptile", "maptile:50051"]

# ---- CPU (default target) ----
FROM ${PYTHON_IMAGE} AS build-cpu
ARG TORCH_SPEC
ARG TORCH_INDEX
ARG SPCONV_SPEC
ARG EXTRAS
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
RUN pip install --upgrade "pip>=24" \
 && pip install --index-url "${TORCH_INDEX}" "${TORCH_SPEC}"
COPY constraints.txt pyproject.toml README.md ./
COPY core/ core/
COPY apps/ apps/
COPY clients/ clients/
COPY services/ services/
RUN pip install -c constraints.txt "${SPCONV_SPEC}" ".[${EXTRAS}]"

FROM ${PYTHON_IMAGE} AS cpu
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PRIORMAP_PERCEPTION_GRPC_HOST=0.0.0.0 \
    PRIORMAP_PERCEPTION_HTTP_HOST=0.0.0.0 \
    PRIORMAP_PERCEPTION_DEVICE=cpu
RUN groupadd --system --gid 10001 priormap \
 && useradd --system --uid 10001 --gid priormap --home-dir /home/priormap --create-home priormap
COPY --from=build-cpu /opt/venv /opt/venv
WORKDIR /home/priormap
USER 10001:10001
# gRPC (inference, health, reflection) and HTTP (REST inference, /healthz, /metrics)
EXPOSE 50061 8082
STOPSIGNAL SIGTERM
CMD ["priormap", "serve", "perception", "--checkpoint", "/models/perception.pt", "--maptile", "maptile:50051"]
