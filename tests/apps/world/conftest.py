"""Shared tiny synthetic worlds (generated once per test session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from priormap_apps.world.generate import WorldConfig, generate_world

TINY = WorldConfig(seed=7, num_logs=2, num_frames=6, width_px=64, val_logs=1)


@pytest.fixture(scope="session")
def tiny_config() -> WorldConfig:
    return TINY


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("world") / "w"
    generate_world(TINY, out)
    return out
