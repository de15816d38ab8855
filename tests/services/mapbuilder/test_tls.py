"""A worker process with TLS on both transports: gRPC (mutual TLS) and Zenoh (TLS via its config file)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest
import zenoh

from priormap import keys
from priormap.transport import ClientTls
from priormap_client import ServiceUnavailable
from priormap_client.jobs import MapBuilderClient
from tests.services.mapbuilder.workers import Worker, start_worker
from tests.support.nats import nats_server
from tests.support.procs import free_port, stop_process
from tests.support.tls import TlsFiles, make_tls

BLOCK = zenoh.CongestionControl.BLOCK  # a submission is a command: never dropped under load


@pytest.fixture(scope="module")
def tls_worker(world: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Worker, TlsFiles]]:
    tmp = tmp_path_factory.mktemp("tls-worker")
    with nats_server(tmp) as nats:
        yield from _tls_worker(world, tmp, nats.url)


def _tls_worker(world: Path, tmp: Path, nats_url: str) -> Iterator[tuple[Worker, TlsFiles]]:
    tls = make_tls(tmp / "certs")
    zenoh_file = tmp / "zenoh.json5"
    zenoh_file.write_text(
        json.dumps(
            {
                "transport": {
                    "link": {
                        "tls": {
                            "root_ca_certificate": str(tls.ca),
                            "listen_certificate": str(tls.cert),
                            "listen_private_key": str(tls.key),
                        }
                    }
                }
            }
        )
    )
    endpoint = f"tls/127.0.0.1:{free_port()}"
    env = {
        "PRIORMAP_MAPBUILDER_GRPC_TLS_CERT_FILE": str(tls.cert),
        "PRIORMAP_MAPBUILDER_GRPC_TLS_KEY_FILE": str(tls.key),
        "PRIORMAP_MAPBUILDER_GRPC_TLS_CLIENT_CA_FILE": str(tls.ca),
        "PRIORMAP_MAPBUILDER_ZENOH_CONFIG_FILE": str(zenoh_file),
        "PRIORMAP_MAPBUILDER_ZENOH_LISTEN": json.dumps([endpoint]),
    }
    client_tls = ClientTls(str(tls.ca), str(tls.cert), str(tls.key))
    worker = start_worker("tw", nats_url, [world], "127.0.0.1:1", tmp, env=env, tls=client_tls)
    try:
        yield Worker(worker.proc, worker.target, endpoint, worker.log), tls
    finally:
        stop_process(worker.proc)


def test_grpc_needs_tls_and_a_client_certificate(tls_worker: tuple[Worker, TlsFiles]) -> None:
    worker, tls = tls_worker
    with MapBuilderClient(worker.target, tls=ClientTls(str(tls.ca), str(tls.cert), str(tls.key))) as client:
        assert client.list_jobs() == []
    for plain in (None, ClientTls(str(tls.ca))):  # plaintext, and TLS without a client certificate
        with (
            MapBuilderClient(worker.target, tls=plain, timeout_s=5) as client,
            pytest.raises(ServiceUnavailable) as err,
        ):
            client.list_jobs()
        assert err.value.field == grpc.StatusCode.UNAVAILABLE.name


def _session(endpoint: str, tls: TlsFiles | None) -> Any:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if tls is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls.ca)))
    return zenoh.open(conf)


def test_zenoh_submissions_arrive_over_tls_only(
    tls_worker: tuple[Worker, TlsFiles], log_dirs: list[Path]
) -> None:
    worker, tls = tls_worker
    events: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_event(sample: zenoh.Sample) -> None:
        with lock:
            events.append(json.loads(sample.payload.to_bytes()))

    body = {"log_dir": str(log_dirs[0] / "missing"), "options": {}}
    with _session(worker.zenoh_endpoint, tls) as session:
        sub = session.declare_subscriber(f"{keys.JOB_EVENTS}/**", on_event)
        plain_endpoint = worker.zenoh_endpoint.replace("tls/", "tcp/")
        with _session(plain_endpoint, None) as plain:
            time.sleep(1.0)
            plain.put(keys.JOB_SUBMIT, json.dumps({**body, "request_id": "plain"}), congestion_control=BLOCK)
        time.sleep(0.5)
        session.put(keys.JOB_SUBMIT, json.dumps({**body, "request_id": "tls"}), congestion_control=BLOCK)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with lock:
                ids = {e.get("request_id") for e in events}
            if "tls" in ids:
                break
            time.sleep(0.1)
        sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub leaves it untyped
    # The drive does not exist, so the submission is refused by field; what matters is who got through.
    assert "tls" in ids and "plain" not in ids, events
