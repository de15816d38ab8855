"""The `priormap` CLI against a real service process: patch, catalog, coverage, and bad input."""

from __future__ import annotations

import json

import grpc
import httpx
import numpy as np
import pytest

from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.cli import run_priormap
from tests.support.procs import maptile_process


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    with maptile_process(
        root / "map.zarr", root, zenoh=False, env={"PRIORMAP_MAPTILE_READ_TOKEN": "reader"}
    ) as mp:
        with MapTileClient(mp.grpc_target, token="reader") as client:
            for i in range(2):
                meta, layers = synthetic_traversal(i, city="PIT", points_per_tile=300)
                client.ingest_traversal(meta, layers)
        yield mp


def test_patch_catalog_coverage(server, tmp_path):
    out = tmp_path / "patch.npz"
    done = run_priormap(
        "patch",
        "--maptile",
        server.grpc_target,
        "--token",
        "reader",
        "--city",
        "PIT",
        "--x",
        "5",
        "--y",
        "5",
        "--yaw-deg",
        "30",
        "--range",
        "40",
        "--log-id",
        "log-0001",
        "--out",
        str(out),
        "--json",
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["traversals"] == ["trav-0000"] and summary["excluded"] == ["trav-0001"]
    assert np.load(out)["xyz_ego"].shape == (summary["points"], 3)
    catalog = run_priormap("catalog", "--maptile", server.grpc_target, "--token", "reader", "--json")
    assert [t["traversal_id"] for t in json.loads(catalog.stdout)] == ["trav-0000", "trav-0001"]
    coverage = run_priormap(
        "coverage", "--maptile", server.grpc_target, "--token", "reader", "--city", "PIT", "--json"
    )
    assert all(row["traversals"] == 2 for row in json.loads(coverage.stdout))


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--city", "pit", "--x", "0", "--y", "0"], "city"),
        (["--city", "PIT", "--x", "0", "--y", "0", "--range", "-1"], "range_m"),
        (["--city", "PIT", "--x", "nan", "--y", "0"], "translation"),
        (["--city", "ATX", "--x", "0", "--y", "0"], "city"),
    ],
)
def test_bad_input_exits_2_with_one_line(server, args, needle):
    done = run_priormap("patch", "--maptile", server.grpc_target, "--token", "reader", *args)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], done.stderr


def test_usage_errors_exit_2():
    assert run_priormap("patch", "--city").returncode == 2
    assert run_priormap("no-such-command").returncode == 2


def test_read_token_when_configured(server):
    with MapTileClient(server.grpc_target) as anonymous:
        from priormap.errors import PermissionDenied

        with pytest.raises(PermissionDenied):
            anonymous.list_traversals()
    done = run_priormap("catalog", "--maptile", server.grpc_target)
    assert done.returncode == 2 and "authorization" in done.stderr
    with grpc.insecure_channel(server.grpc_target) as channel:  # health stays open for probes
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        assert (
            health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5).status == 1
        )
    with httpx.Client(base_url=server.http_base, timeout=5) as http:
        assert http.get("/v1/catalog").status_code == 401
        assert http.get("/v1/catalog", headers={"Authorization": "Bearer reader"}).status_code == 200
        assert http.get("/healthz").status_code == 200
