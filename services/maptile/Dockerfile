# syntax=docker/dockerfile:1
# Map-tile service image: CPU only, no torch (the `maptile` extra).
# Build from the repository root (the context must hold constraints.txt and the sources):
#   docker build -f services/maptile/Dockerfile -t priormap/maptile:dev .
ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: a virtual environment with the distribution and its pinned dependencies ----
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# Dependencies change less often than the code: pin the layer on the metadata first.
COPY constraints.txt pyproject.toml README.md ./
COPY core/ core/
COPY apps/ apps/
COPY clients/ clients/
COPY services/ services/
RUN pip install --upgrade "pip>=24" \
 && pip install -c constraints.txt ".[maptile]"

# ---- runtime: the environment only, a non-root user ----
FROM ${PYTHON_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PRIORMAP_MAPTILE_GRPC_HOST=0.0.0.0 \
    PRIORMAP_MAPTILE_HTTP_HOST=0.0.0.0 \
    PRIORMAP_MAPTILE_STORE=/var/lib/priormap/map.zarr
RUN groupadd --system --gid 10001 priormap \
 && useradd --system --uid 10001 --gid priormap --home-dir /home/priormap --create-home priormap \
 && mkdir -p /var/lib/priormap \
 && chown priormap:priormap /var/lib/priormap
COPY --from=build /opt/venv /opt/venv
WORKDIR /home/priormap
USER 10001:10001
# gRPC (MapTileService, health, reflection) and HTTP (REST, /healthz, /metrics)
EXPOSE 50051 50052 8081
STOPSIGNAL SIGTERM
CMD ["priormap", "serve", "maptile"]
