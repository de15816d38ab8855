"""`priormap ingest` end to end against a real map-tile process, and the `serve mapbuilder` arguments."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from priormap_apps.cli.ingest import register_serve
from priormap_apps.cli.main import main
from priormap_client.maptile import MapTileClient
from tests.services.mapbuilder.conftest import CAMS
from tests.support.procs import MapTileProcess


def test_ingest_command_writes_a_traversal(
    log_dirs: list[Path], maptile: MapTileProcess, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [
        "ingest",
        str(log_dirs[0]),
        "--backend",
        "oracle",
        "--features",
        "oracle-semantic",
        "--maptile",
        maptile.grpc_target,
        "--cameras",
        *CAMS,
        "--frames-per-chunk",
        "3",
        "--pca-dir",
        str(tmp_path / "pca"),
        "--json",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    result = json.loads(out[out.index("{") :])
    assert result["traversal_id"] == log_dirs[0].name and result["oracle"] is True
    assert result["commit"]["point_count"] == result["points"] > 0
    with MapTileClient(maptile.grpc_target) as client:
        assert [t.meta.traversal_id for t in client.list_traversals()] == [log_dirs[0].name]


def test_ingest_bad_input_exits_2_with_one_line(
    tmp_path: Path, maptile: MapTileProcess, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["ingest", str(tmp_path / "absent"), "--backend", "oracle", "--maptile", maptile.grpc_target])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("priormap: error: log_dir:")
    with MapTileClient(maptile.grpc_target) as client:
        assert client.list_traversals() == []


def test_serve_mapbuilder_arguments_build_valid_settings(tmp_path: Path) -> None:
    from priormap_mapbuilder.settings import load_settings

    parser = argparse.ArgumentParser()
    register_serve(parser.add_subparsers(dest="service"))
    args = parser.parse_args(
        [
            "mapbuilder",
            "--nats-url",
            "nats://127.0.0.1:4333,nats://127.0.0.1:4334",
            "--data-root",
            str(tmp_path),
            "--backend",
            "oracle",
            "--grpc-port",
            "0",
            "--no-zenoh",
            "--no-worker",
        ]
    )
    settings = load_settings(
        nats_url=args.nats_url,
        data_roots=args.data_root,
        default_reconstruction=args.backend,
        grpc_port=args.grpc_port,
        zenoh_enabled=False if args.no_zenoh else None,
        worker_enabled=False if args.no_worker else None,
    )
    assert settings.data_roots == [str(tmp_path)] and settings.default_reconstruction == "oracle"
    assert not settings.zenoh_enabled and not settings.worker_enabled and args.run.__name__ == "run_serve"
    from priormap_mapbuilder.worker import queue_config

    assert queue_config(settings).servers == ("nats://127.0.0.1:4333", "nats://127.0.0.1:4334")
    with pytest.raises(ValueError, match="default_reconstruction"):
        load_settings(default_reconstruction="colmap")
    with pytest.raises(ValueError, match="extra"):
        load_settings(no_such_knob=1)
    with pytest.raises(ValueError, match="jobs_dir"):  # the directory queue is gone
        load_settings(jobs_dir=str(tmp_path))
    with pytest.raises(ValueError, match="heartbeat_interval_s"):
        load_settings(heartbeat_interval_s=30, lease_timeout_s=10)
