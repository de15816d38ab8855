"""`priormap train` end to end on a copy of the real AV2 fixture log (tiny preset, two steps)."""

from __future__ import annotations

from pathlib import Path

from priormap.cli.main import main

from ..data.av2_fixture import make_log_copy


def test_train_cli_runs_and_resumes(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path / "data", extra_sweeps=2)
    out = tmp_path / "run"
    args = [
        "train",
        "--config",
        "tiny:no-prior",
        "--data",
        str(root),
        "--interval",
        "1",
        "--num-workers",
        "0",
        "--warmup-steps",
        "1",
        "--log-every",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main([*args, "--steps", "2"]) == 0
    assert (out / "last.pt").is_file()
    assert len((out / "metrics.csv").read_text().splitlines()) == 3
    assert main([*args, "--steps", "3", "--resume", "auto"]) == 0
    assert len((out / "metrics.csv").read_text().splitlines()) == 4
    assert main([*args, "--steps", "0"]) == 2
