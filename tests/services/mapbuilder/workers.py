"""Start real map-builder worker processes on loopback for tests."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from priormap.transport import ClientTls
from tests.support.procs import free_port, stop_process, wait_grpc_healthy


@dataclass
class Worker:
    proc: subprocess.Popen[bytes]
    target: str
    zenoh_endpoint: str
    log: Path


def start_worker(
    name: str,
    nats_url: str,
    roots: list[Path],
    maptile: str,
    tmp: Path,
    connect: str = "",
    lease_s: float = 30.0,
    env: dict[str, str] | None = None,
    tls: ClientTls | None = None,
) -> Worker:
    """A healthy `priormap_mapbuilder.main` process on free loopback ports; `env` overrides settings."""
    port, zport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    full_env = dict(
        os.environ,
        PRIORMAP_MAPBUILDER_NATS_URL=nats_url,
        PRIORMAP_MAPBUILDER_DATA_ROOTS=json.dumps([str(r) for r in roots]),
        PRIORMAP_MAPBUILDER_PCA_DIR=str(tmp / "pca"),
        PRIORMAP_MAPBUILDER_MAPTILE_TARGET=maptile,
        PRIORMAP_MAPBUILDER_GRPC_PORT=str(port),
        PRIORMAP_MAPBUILDER_WORKER_ID=name,
        PRIORMAP_MAPBUILDER_ZENOH_LISTEN=json.dumps([endpoint]),
        PRIORMAP_MAPBUILDER_ZENOH_CONNECT=json.dumps([connect] if connect else []),
        PRIORMAP_MAPBUILDER_POLL_INTERVAL_S="0.2",
        PRIORMAP_MAPBUILDER_HEARTBEAT_INTERVAL_S="0.5",
        PRIORMAP_MAPBUILDER_LEASE_TIMEOUT_S=str(lease_s),
        PRIORMAP_MAPBUILDER_PLANESWEEP_PLANES="64",
    )
    full_env.update(env or {})
    log = tmp / f"{name}.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "priormap_mapbuilder.main"],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=full_env,
        )
    target = f"127.0.0.1:{port}"
    try:
        wait_grpc_healthy(target, proc=proc, tls=tls)
    except BaseException:
        stop_process(proc)
        raise RuntimeError(log.read_text()) from None
    return Worker(proc, target, endpoint, log)
