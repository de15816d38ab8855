"""Size limits of the source (outside tests): files of at most 600 lines, functions of at most 80.

Run by `make lint`. A file or function over its limit fails the check unless it is listed in
`EXCEPTIONS` with the reason it is still that long; a listed entry that is back under its limit fails
too, so the list only shrinks.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOTS = ("core", "services", "clients", "apps")
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80

EXCEPTIONS: dict[str, str] = {
    # functions
    "apps/priormap_apps/world/render.py::raycast": "one vectorised ray-casting kernel; splitting costs speed",
    "core/priormap/data/dataset.py::collate": "every Batch field in one place, each padded its own way",
    "services/perception/priormap_perception/model/denoising.py::make_denoising": "denoising queries "
    "and their attention mask in the order of SparseDrive's",
}


def _functions(tree: ast.AST) -> list[tuple[str, int]]:
    """(name, lines) of every function and method."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            assert node.end_lineno is not None
            found.append((node.name, node.end_lineno - node.lineno + 1))
    return found


def violations(root: Path) -> dict[str, int]:
    """Every file and `file::function` over its limit, with its length."""
    over: dict[str, int] = {}
    for top in ROOTS:
        for path in sorted((root / top).rglob("*.py")):
            if "_pb2" in path.name:
                continue  # generated stubs
            name = path.relative_to(root).as_posix()
            text = path.read_text()
            lines = text.count("\n") + 1
            if lines > MAX_FILE_LINES:
                over[name] = lines
            for function, length in _functions(ast.parse(text)):
                if length > MAX_FUNCTION_LINES:
                    over[f"{name}::{function}"] = length
    return over


def main() -> int:
    """Print what breaks the limits and is not excepted, and exceptions no longer needed."""
    over = violations(Path(__file__).resolve().parents[1])
    failures = [f"{name}: {length} lines" for name, length in over.items() if name not in EXCEPTIONS]
    failures += [f"{name}: within its limit now, unlist it" for name in EXCEPTIONS if name not in over]
    for line in failures:
        print(line)  # the report of a lint step
    if failures:
        print(f"limits: {MAX_FILE_LINES} lines a file, {MAX_FUNCTION_LINES} a function")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
