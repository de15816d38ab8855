"""Start real service processes on loopback for tests, and always stop them."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from priormap.transport import ClientTls, grpc_channel


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop_process(proc: subprocess.Popen[bytes], grace_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after the grace period."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=grace_s)


def wait_grpc_healthy(
    target: str,
    timeout_s: float = 30.0,
    proc: subprocess.Popen[bytes] | None = None,
    tls: ClientTls | None = None,
) -> None:
    """Poll the standard health service until it reports SERVING (over TLS when `tls` is given)."""
    deadline = time.monotonic() + timeout_s
    with grpc_channel(target, [], tls) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"service exited early with code {proc.returncode}")
            try:
                reply = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=1.0)
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.1)
    raise TimeoutError(f"{target} did not become healthy in {timeout_s} s")


@dataclass
class MapTileProcess:
    """A running `priormap serve maptile`."""

    proc: subprocess.Popen[bytes]
    grpc_target: str
    http_base: str
    zenoh_endpoint: str
    log_path: Path
    flight_location: str = ""  # grpc+tcp://127.0.0.1:PORT (grpc+tls:// with TLS) when Flight is on

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def start_maptile(
    store: Path | str,
    log_dir: Path,
    *,
    env: dict[str, str] | None = None,
    extra: Sequence[str] = (),
    zenoh: bool = True,
    cwd: Path | None = None,
    tls: ClientTls | None = None,
    zenoh_link: str = "tcp",
    flight: bool = False,
) -> MapTileProcess:
    """Start the map-tile service as a process with free loopback ports and wait until healthy.

    With `tls`, the health check goes over TLS (the service then needs its certificate settings in
    `env`); `zenoh_link` "tls" listens for Zenoh over TLS (its certificates in a Zenoh config file);
    `flight` serves Arrow Flight too, on another free port.
    """
    grpc_port, http_port, zenoh_port = free_port(), free_port(), free_port()
    flight_port = free_port() if flight else 0
    endpoint = f"{zenoh_link}/127.0.0.1:{zenoh_port}"
    args = [
        sys.executable,
        "-m",
        "priormap_apps.cli.main",
        "serve",
        "maptile",
        "--store",
        str(store),
        "--grpc-port",
        str(grpc_port),
        "--http-port",
        str(http_port),
    ]
    args += ["--zenoh-listen", endpoint] if zenoh else ["--no-zenoh"]
    args += ["--flight-port", str(flight_port)] if flight else []
    args += list(extra)
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"maptile-{grpc_port}.log"
    full_env = {**os.environ, "PRIORMAP_MAPTILE_REFRESH_INTERVAL_S": "0.5", **(env or {})}
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=full_env, cwd=cwd)
    target = f"127.0.0.1:{grpc_port}"
    try:
        wait_grpc_healthy(target, proc=proc, tls=tls)
    except BaseException:
        stop_process(proc)
        raise RuntimeError(f"maptile failed to start:\n{log_path.read_text(errors='replace')}") from None
    scheme = "grpc+tls" if tls is not None else "grpc+tcp"
    location = f"{scheme}://127.0.0.1:{flight_port}" if flight else ""
    return MapTileProcess(proc, target, f"http://127.0.0.1:{http_port}", endpoint, log_path, location)


@contextlib.contextmanager
def maptile_process(store: Path | str, log_dir: Path, **kwargs: object) -> Iterator[MapTileProcess]:
    """Context manager around `start_maptile` that always stops the process."""
    mp = start_maptile(store, log_dir, **kwargs)  # type: ignore[arg-type]
    try:
        yield mp
    finally:
        stop_process(mp.proc)


@dataclass
class PerceptionProcess:
    """A running `priormap serve perception`."""

    proc: subprocess.Popen[bytes]
    grpc_target: str
    http_base: str
    log_path: Path


def start_perception(
    checkpoint: Path,
    maptile_target: str,
    log_dir: Path,
    *,
    zenoh_connect: str = "",
    extra: Sequence[str] = (),
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
) -> PerceptionProcess:
    """Start the perception service as a process on free loopback ports and wait until healthy."""
    grpc_port, http_port = free_port(), free_port()
    args = [
        sys.executable,
        "-m",
        "priormap_apps.cli.main",
        "serve",
        "perception",
        "--checkpoint",
        str(checkpoint),
        "--maptile",
        maptile_target,
        "--grpc-port",
        str(grpc_port),
        "--http-port",
        str(http_port),
    ]
    args += ["--zenoh-connect", zenoh_connect] if zenoh_connect else ["--no-zenoh"]
    args += list(extra)
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"perception-{grpc_port}.log"
    full_env = dict(
        os.environ, PRIORMAP_PERCEPTION_MAPTILE_RETRY_S="0.5", PRIORMAP_PERCEPTION_THREADS="1", **(env or {})
    )
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=full_env, cwd=cwd)
    target = f"127.0.0.1:{grpc_port}"
    try:
        wait_grpc_healthy(target, timeout_s=120, proc=proc)
    except BaseException:
        stop_process(proc)
        raise RuntimeError(f"perception failed to start:\n{log_path.read_text(errors='replace')}") from None
    return PerceptionProcess(proc, target, f"http://127.0.0.1:{http_port}", log_path)
