"""Every example of README.md runs: its `sh` and `python` blocks, and the flags of its inline commands.

A block whose first line is a comment starting with `skip:` is not run (minutes of work, or a service
this test does not start); its Python imports are still executed and type-checked, and its `priormap`
commands' flags checked. The Python blocks run against a real map-tile service on loopback with two
synthetic drives.
"""

from __future__ import annotations

import argparse
import ast
import os
import re
import shlex
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from priormap.mapformat import TileKey
from priormap_apps.cli.main import build_parser
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCK = re.compile(r"^```(sh|python)\n(.*?)^```$", re.MULTILINE | re.DOTALL)
BLOCKS = [(m.group(1), m.group(2)) for m in BLOCK.finditer(README)]
SKIP = re.compile(r"^#\s*skip:")


def _runnable(language: str) -> list[str]:
    return [code for lang, code in BLOCKS if lang == language and not SKIP.match(code)]


def _commands(
    parser: argparse.ArgumentParser, words: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    yield words, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*words, name))


COMMANDS = dict(_commands(build_parser()))
INLINE = re.compile(r"`((?:\.venv/bin/)?priormap [^`]+)`")


def _command_lines() -> Iterator[str]:
    """Every `priormap ...` command of the README: inline spans and lines of sh blocks."""
    for match in INLINE.finditer(README):
        yield match.group(1)
    for lang, code in BLOCKS:
        if lang == "sh":
            yield from (line for line in code.replace("\\\n", " ").splitlines() if "priormap " in line)


def _unknown_flags(line: str) -> list[str]:
    """The flags of one command line that its command does not take."""
    text = line[line.index("priormap ") :].split("||", maxsplit=1)[0].split("#", maxsplit=1)[0]
    words = shlex.split(text.replace("[", " ").replace("]", " ").replace("...", " "))[1:]
    path: tuple[str, ...] = ()
    while words and (*path, words[0]) in COMMANDS:
        path = (*path, words.pop(0))
    parser = COMMANDS[path]
    known = {s for a in parser._actions for s in a.option_strings}
    if parser.get_default("passes_unknown_args"):
        return []  # `bench` parts parse their own flags
    return [w.split("=")[0] for w in words if w.startswith("--") and w.split("=")[0] not in known]


def test_readme_has_examples() -> None:
    assert _runnable("sh") and _runnable("python")
    assert any(SKIP.match(code) for _, code in BLOCKS)


@pytest.mark.parametrize("line", sorted(set(_command_lines())))
def test_inline_command_flags_exist(line: str) -> None:
    assert not _unknown_flags(line), f"{line}: unknown flags {_unknown_flags(line)}"


def test_skipped_python_blocks_import() -> None:
    for lang, code in BLOCKS:
        if lang == "python" and SKIP.match(code):
            tree = ast.parse(code)
            imports = [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)]
            exec(compile(ast.Module(body=imports, type_ignores=[]), "README.md", "exec"), {})


def _run(argv: list[str], cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """Run one example in `cwd`, bounded in time; it must succeed."""
    done = subprocess.run(argv, cwd=cwd, env=env, check=False, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


@pytest.mark.parametrize("index", range(len(_runnable("sh"))))
def test_shell_block_runs(index: int, tmp_path: Path) -> None:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    _run(["bash", "-e", "-c", _runnable("sh")[index]], tmp_path, env)


@pytest.fixture(scope="module")
def maptile(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    root = tmp_path_factory.mktemp("readme")
    with maptile_process(root / "map.zarr", root, zenoh=False) as service:
        tiles = [TileKey("SYN", tx, ty) for tx in range(-1, 1) for ty in range(-1, 1)]
        with MapTileClient(service.grpc_target) as client:
            for i in range(2):
                meta, layers = synthetic_traversal(i, city="SYN", tiles=tiles, points_per_tile=500)
                client.ingest_traversal(meta, layers)
        yield service.grpc_target


@pytest.mark.parametrize("index", range(len(_runnable("python"))))
def test_python_block_runs(index: int, maptile: str, tmp_path: Path) -> None:
    env = dict(os.environ, PRIORMAP_MAPTILE_ADDR=maptile)
    done = _run([sys.executable, "-c", _runnable("python")[index]], tmp_path, env)
    assert " points from " in done.stdout


def test_python_blocks_type_check(tmp_path: Path) -> None:
    """Every Python block, skipped ones included, passes `mypy --strict` (the repository's cache)."""
    files = []
    for index, (lang, code) in enumerate(BLOCKS):
        if lang == "python":
            files.append(tmp_path / f"readme_block_{index}.py")
            files[-1].write_text(code)
    done = subprocess.run(
        [sys.executable, "-m", "mypy", "--strict", "--no-error-summary", *map(str, files)],
        cwd=ROOT,
        check=False,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
