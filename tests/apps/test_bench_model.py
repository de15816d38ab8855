"""`priormap bench model`: one row per prior size, with the map encoder's share measured beside the frame."""

from __future__ import annotations

import argparse
import json

import pytest

from priormap.errors import InvalidArgument
from priormap_apps.bench import perception


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    perception.add_arguments(parser)
    return parser.parse_args(
        ["--config", "tiny", "--iterations", "1", "--warmup", "0", "--threads", "1", *argv]
    )


def test_each_prior_size_gets_a_row_in_ascending_order(capsys: pytest.CaptureFixture[str]) -> None:
    assert perception.run(_args("--prior-points", "20000", "500")) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [json.loads(line) for line in lines if line.startswith("{")]
    assert [r["prior_points"] for r in rows] == [500, 20000]
    assert 0 < rows[0]["voxels"] <= 500 < rows[1]["voxels"] <= 20000
    for row in rows:
        assert 0 < row["voxelise_ms"] < row["map_encoder_ms"]  # the encoder's time includes its voxeliser
        assert row["latency_ms_median"] > 0 and row["peak_memory_mb"] > 0
    assert lines[-4].startswith("prior_points | voxels | voxelise_ms") and lines[-2].startswith("20000 | ")
    assert (
        lines[-1].startswith("voxeliser per point at 20000 / at 500 points:") and "goal <= 1.5x" in lines[-1]
    )


def test_the_linear_goal_compares_the_cost_per_point_of_the_smallest_and_largest_prior() -> None:
    def row(points: int, ms: float) -> dict[str, float]:
        return {"prior_points": points, "voxelise_ms": ms}

    linear = perception.linear_voxeliser_goal([row(0, 0.0), row(1000, 1.0), row(10_000, 12.0)])
    assert linear is not None and "1.20x" in linear and linear.endswith(": met")
    sorting = perception.linear_voxeliser_goal([row(1000, 1.0), row(10_000, 20.0)])
    assert sorting is not None and "2.00x" in sorting and sorting.endswith("NOT met")
    assert perception.linear_voxeliser_goal([row(0, 0.0), row(1000, 1.0)]) is None


def test_a_camera_only_model_runs_once_without_a_prior(capsys: pytest.CaptureFixture[str]) -> None:
    perception.run(_args("--config", "tiny:no-prior", "--prior-points", "100", "1000"))
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [(r["prior_points"], r["voxels"], r["voxelise_ms"]) for r in rows] == [(0, 0, 0.0)]


def test_absurd_sizes_and_counts_are_refused() -> None:
    with pytest.raises(InvalidArgument, match="prior_points"):
        perception.run(_args("--prior-points", "-1"))
    with pytest.raises(InvalidArgument, match="prior_points"):
        perception.run(_args("--prior-points", str(10**12)))
    for flag in ("--iterations", "--batch-size"):
        with pytest.raises(InvalidArgument, match="iterations"):
            perception.run(_args(flag, "0"))
