from __future__ import annotations

import json
from pathlib import Path

import pytest

from priormap_apps.bench import changes
from priormap_apps.cli.main import main


def test_the_culled_visibility_test_agrees_with_projecting_every_point_in_reach() -> None:
    row = changes.measure(layers=1, frames=2)
    assert row["agree"] is True
    assert 0 < row["seen_through"] < row["prior_points"]  # the drive sees through part of the street
    assert row["views"] == 14 and row["culled_s"] > 0 and row["in_reach_s"] > 0


def test_the_command_prints_and_writes_one_row_per_prior_size(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "rows.json"
    assert main(["bench", "changes", "--layers", "1", "2", "--frames", "1", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["layers"] for r in rows] == [1, 2] and rows[1]["prior_points"] == 2 * rows[0]["prior_points"]
    assert capsys.readouterr().out.count("| True |") == 2


@pytest.mark.parametrize("flags", [["--layers", "0"], ["--frames", "-1"], ["--layers", "x"]])
def test_a_bad_size_exits_2_naming_the_flag(flags: list[str], capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        main(["bench", "changes", *flags])
    assert exc.value.code == 2 and flags[0] in capsys.readouterr().err
