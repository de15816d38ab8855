"""The source keeps its size limits (`scripts/check_sizes.py`, also run by `make lint`)."""

from __future__ import annotations

import runpy
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "check_sizes.py"


def test_no_file_or_function_is_over_its_limit_without_a_listed_reason() -> None:
    check = runpy.run_path(str(SCRIPT))
    over = check["violations"](SCRIPT.parents[1])
    exceptions = check["EXCEPTIONS"]
    assert sorted(set(over) - set(exceptions)) == [], "over the limit and not listed"
    assert sorted(set(exceptions) - set(over)) == [], "listed but within the limit now"
    assert all(reason.strip() for reason in exceptions.values())
