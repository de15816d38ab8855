"""`priormap demo --maptile-only` on a real map-tile process: four drives written over gRPC, their Zenoh
events, and patches whose exclusions follow the rules (the live drive and the one 60 s after it)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from priormap_apps.cli.main import main


def test_the_maptile_showcase_writes_reads_and_excludes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["demo", "--maptile-only", "--workdir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.count("ingested ") == 4
    assert "received 36 Zenoh 'tile updated' events" in out  # one per tile of each drive
    rows = {line[:40].strip(): line[40:].split() for line in out.splitlines() if "/" in line[40:]}
    assert rows["all traversals"][-1] == "-"  # nothing excluded
    live = rows["drive 2 live: exclude log + 120 s"]
    assert live[-1] == "trav-0002,trav-0003" and "trav-0002" not in live[-3]
    assert int(rows["all traversals"][0]) > int(live[0]) > 0
    assert re.search(r"Zenoh patch query \(R = 20 m, no descriptors\): [1-9]\d* points", out)
    assert "REST catalog: 4 traversals; coverage: 4-4 traversals over 9 tiles" in out
