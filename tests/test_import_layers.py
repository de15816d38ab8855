"""The import direction holds: kernel <- vehicle SDK <- services <- applications (import-linter contracts
in `pyproject.toml`, also run by `make lint`)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")
PACKAGES = ("priormap", "priormap_client", "priormap_maptile", "priormap_perception", "priormap_mapbuilder")


def _lint(cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT), "--config", "pyproject.toml", "--no-cache"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )


def test_the_tree_keeps_every_contract() -> None:
    done = _lint(ROOT)
    assert done.returncode == 0, done.stdout[-3000:]
    assert "0 broken" in done.stdout


def test_the_contracts_refuse_a_kernel_module_that_imports_an_application(tmp_path: Path) -> None:
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    for name in (*PACKAGES, "priormap_apps"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text("")
    (tmp_path / "priormap" / "keys.py").write_text("import priormap_apps\n")
    (tmp_path / "priormap_client" / "cache.py").write_text("import torch\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    done = _lint(tmp_path, env)
    assert done.returncode == 1
    assert "priormap.keys -> priormap_apps" in done.stdout
    assert "priormap_client.cache -> torch" in done.stdout
    assert "2 broken" in done.stdout
