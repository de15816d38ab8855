"""Fixtures of the map-builder tests: a tiny synthetic world per session, real map-tile and NATS processes."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from priormap.processes import NatsServer
from priormap_apps.world.generate import WorldConfig, generate_world
from tests.support.nats import nats_server
from tests.support.procs import MapTileProcess, maptile_process

# 2 logs x 6 frames at 64 px: seconds to generate, enough for chunks of 3 and a few tiles.
WORLD = WorldConfig(seed=3, num_logs=2, num_frames=6, width_px=64)
CAMS = ("ring_front_left", "ring_side_left", "ring_front_right")


@pytest.fixture(scope="session")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("mbworld") / "w"
    generate_world(WORLD, out)
    return out


@pytest.fixture(scope="session")
def log_dirs(world: Path) -> list[Path]:
    return sorted((world / "train").iterdir())


@pytest.fixture
def world_copy(world: Path, tmp_path: Path) -> Path:
    """A private copy of the world that a test may damage."""
    dst = tmp_path / "wcopy"
    shutil.copytree(world, dst)
    return dst


@pytest.fixture
def maptile(tmp_path: Path) -> Iterator[MapTileProcess]:
    with maptile_process(tmp_path / "map.zarr", tmp_path / "logs", zenoh=False) as mp:
        yield mp


@pytest.fixture
def nats(tmp_path: Path) -> Iterator[NatsServer]:
    """A private nats-server for one test."""
    with nats_server(tmp_path) as server:
        yield server
