"""The `priormap` command line run as a user runs it: a child process, its output captured."""

from __future__ import annotations

import os
import subprocess
import sys


def run_priormap(
    *args: str, timeout: float = 60, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """`priormap ARGS` in a child process (this Python), bounded in time; never raises on its exit code."""
    return subprocess.run(
        [sys.executable, "-m", "priormap_apps.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        env=dict(os.environ, **(env or {})),
    )
