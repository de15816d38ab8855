"""The TLS deployment files work: docker-compose.tls.yml, and deploy/components/tls (kustomize component,
Zenoh router and client configurations), with throw-away certificates on loopback."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import pytest
import yaml
import zenoh
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from priormap.transport import zenoh_config
from tests.deploy.deployfiles import (
    ENV_PREFIX,
    REPO,
    compose,
    compose_environment,
    interpolate_tree,
    kubectl,
    settings_class,
)
from tests.support.procs import free_port

COMPONENT = REPO / "deploy" / "components" / "tls"
MOUNT = "/etc/priormap/tls/"
TLS_SERVICES = {"maptile": 50051, "perception": 50061, "mapbuilder": 50053}  # gRPC ports, all over TLS


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The files make-dev-certs.sh writes (ca.crt, tls.crt, tls.key), made by that script."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make test certificates")
    directory = tmp_path_factory.mktemp("certs")
    subprocess.run([str(COMPONENT / "make-dev-certs.sh"), str(directory)], check=True, capture_output=True)
    return directory


def _mounted(text: str, certs: Path) -> str:
    return text.replace(MOUNT, f"{certs}/")


# ---------------------------------------------------------------- compose


def test_compose_tls_sets_only_real_settings() -> None:
    resolved = interpolate_tree(compose("docker-compose.tls.yml"), {"PRIORMAP_TLS_DIR": "/tls"})
    for name, entry in resolved["services"].items():
        env = compose_environment(entry)
        prefix = ENV_PREFIX.get(name)
        if prefix is None:
            continue
        fields = set(settings_class(name).model_fields)
        unknown = [k for k in env if k.startswith(prefix) and k[len(prefix) :].lower() not in fields]
        assert not unknown, f"{name}: {unknown}"
        assert "tls/zenoh:7447" in env[f"{prefix}ZENOH_CONNECT"]
        assert env[f"{prefix}GRPC_TLS_CERT_FILE"] and env[f"{prefix}ZENOH_CONFIG_FILE"], name


@pytest.fixture
def tls_health_server(certs: Path) -> Iterator[tuple[int, health.HealthServicer]]:
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    credentials = grpc.ssl_server_credentials(
        [((certs / "tls.key").read_bytes(), (certs / "tls.crt").read_bytes())]
    )
    port = server.add_secure_port("127.0.0.1:0", credentials)
    server.start()
    yield port, servicer
    server.stop(0)


@pytest.mark.parametrize("name", sorted(TLS_SERVICES))
def test_compose_tls_healthchecks_speak_tls(name: str, certs: Path, tls_health_server: Any) -> None:
    port, servicer = tls_health_server
    test = compose("docker-compose.tls.yml")["services"][name]["healthcheck"]["test"]
    assert test[:3] == ["CMD", "python", "-c"]
    code = _mounted(test[3], certs).replace(f"127.0.0.1:{TLS_SERVICES[name]}", f"127.0.0.1:{port}")

    def run() -> int:
        return subprocess.run(
            [sys.executable, "-c", code], capture_output=True, timeout=30, check=False
        ).returncode

    servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    assert run() == 0
    servicer.set("", health_pb2.HealthCheckResponse.NOT_SERVING)
    assert run() == 1


# ---------------------------------------------------------------- Zenoh router and client files


def _router(certs: Path, port: int) -> zenoh.Config:
    path = certs / "router.json5"
    path.write_text(_mounted((COMPONENT / "router.json5").read_text(), certs))
    config = zenoh.Config.from_file(str(path))
    config.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    config.insert_json5("plugins_loading/enabled", "false")  # the REST plugin is zenohd's, not the library's
    return config


def test_zenoh_files_connect_a_service_to_the_router_over_mutual_tls(certs: Path) -> None:
    port = free_port()
    client_file = certs / "client.json5"
    client_file.write_text(_mounted((COMPONENT / "client.json5").read_text(), certs))
    got: list[bytes] = []
    seen = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append(sample.payload.to_bytes())
        seen.set()

    with zenoh.open(_router(certs, port)) as router:
        router.declare_subscriber("priormap/**", on_sample)
        endpoint = f"tls/localhost:{port}"
        with zenoh.open(zenoh_config("client", [endpoint], [], False, str(client_file))) as client:
            time.sleep(0.5)
            client.put("priormap/v1/test", b"over tls")
            assert seen.wait(10), "nothing arrived over TLS"
        # Without the client certificate (mutual TLS) and without TLS, no connection is made.
        bare = certs / "bare.json5"
        bare.write_text(
            json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.crt")}}}})
        )
        for refused in (
            zenoh_config("client", [endpoint], [], False, str(bare)),
            zenoh_config("client", [f"tcp/127.0.0.1:{port}"], [], False),
        ):
            with pytest.raises(zenoh.ZError):
                zenoh.open(refused)
    assert got == [b"over tls"]


# ---------------------------------------------------------------- kustomize component


def test_the_tls_component_renders_over_an_overlay(tmp_path: Path) -> None:
    kubectl()  # skips without kubectl
    deploy = tmp_path / "deploy"
    shutil.copytree(REPO / "deploy", deploy)
    overlay = deploy / "overlays" / "tls-check"
    overlay.mkdir()
    (overlay / "kustomization.yaml").write_text(
        "apiVersion: kustomize.config.k8s.io/v1beta1\nkind: Kustomization\n"
        "resources: [../dev]\ncomponents: [../../components/tls]\n"
    )
    out = subprocess.run(
        [kubectl(), "kustomize", str(overlay)], capture_output=True, text=True, timeout=60, check=True
    ).stdout
    objects = {(d["kind"], d["metadata"]["name"]): d for d in yaml.safe_load_all(out) if d}
    for name in ("maptile", "perception", "mapbuilder", "mapbuilder-api", "zenoh-router"):
        pod = objects[("Deployment", name)]["spec"]["template"]["spec"]
        assert any(v.get("secret", {}).get("secretName") == "priormap-tls" for v in pod["volumes"]), name
    for deployment in (*TLS_SERVICES, "mapbuilder-api"):
        name = deployment.removesuffix("-api")
        container = objects[("Deployment", deployment)]["spec"]["template"]["spec"]["containers"][0]
        env = {e["name"]: e.get("value", "") for e in container["env"]}
        assert "tls/zenoh-router:7447" in env[f"{ENV_PREFIX[name]}ZENOH_CONNECT"], name
        fields = set(settings_class(name).model_fields)
        prefix = ENV_PREFIX[name]
        assert all(k[len(prefix) :].lower() in fields for k in env if k.startswith(prefix)), name
        assert env[f"{prefix}GRPC_TLS_CERT_FILE"] and env[f"{prefix}ZENOH_CONFIG_FILE"], name
        if name != "maptile":
            assert env[f"{prefix}MAPTILE_TLS_CA_FILE"], name
        # kubelet's gRPC probes speak no TLS: each is the same health check run over TLS
        # (map-tile's liveness is GET /healthz on the REST port, which stays plaintext).
        probes = ("startupProbe", "readinessProbe") + (() if name == "maptile" else ("livenessProbe",))
        for probe in probes:
            assert "grpc" not in container[probe], (name, probe)
            assert "ssl_channel_credentials" in str(container[probe]["exec"]), (name, probe)
    routers = [d for (kind, n), d in objects.items() if kind == "ConfigMap" and n.startswith("zenoh-router")]
    assert len(routers) == 1 and "tls/0.0.0.0:7447" in routers[0]["data"]["router.json5"]
