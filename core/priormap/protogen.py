"""Generate the Python protobuf/gRPC stubs of `proto/priormap/v1` with the pinned grpcio-tools.

Usage: `python -m priormap.protogen [--check]`. With `--check`, the stubs are generated into a temporary
directory and compared with the committed ones; the exit code is 1 when they differ (stale stubs).
"""

from __future__ import annotations

import argparse
import filecmp
import shutil
import sys
import sysconfig
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO_ROOT / "proto"
OUT_ROOT = REPO_ROOT / "core"
STUB_DIR = Path("priormap") / "v1"


def _plugin_path(name: str) -> str:
    scripts = Path(sysconfig.get_path("scripts"))
    candidate = scripts / name
    found = shutil.which(name) if not candidate.exists() else str(candidate)
    if not found:
        raise SystemExit(f"protogen: {name} not found; install the dev extra")
    return found


def generate(out_root: Path) -> list[Path]:
    """Run protoc over every .proto file; returns the generated files relative to `out_root`."""
    from grpc_tools import protoc  # dev dependency, imported only here

    protos = sorted(str(p.relative_to(PROTO_ROOT)) for p in (PROTO_ROOT / STUB_DIR).glob("*.proto"))
    include = str(Path(protoc.__file__).parent / "_proto")
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out_root}",
        f"--grpc_python_out={out_root}",
        f"--plugin=protoc-gen-mypy={_plugin_path('protoc-gen-mypy')}",
        f"--plugin=protoc-gen-mypy_grpc={_plugin_path('protoc-gen-mypy_grpc')}",
        f"--mypy_out={out_root}",
        f"--mypy_grpc_out={out_root}",
        *protos,
    ]
    (out_root / STUB_DIR).mkdir(parents=True, exist_ok=True)
    if protoc.main(args) != 0:
        raise SystemExit("protogen: protoc failed")
    init = out_root / STUB_DIR / "__init__.py"
    init.write_text(
        '"""Generated protobuf/gRPC stubs of proto/priormap/v1 (do not edit; run make stubs)."""\n'
    )
    return sorted(p.relative_to(out_root) for p in (out_root / STUB_DIR).iterdir() if p.is_file())


def stale_files() -> list[str]:
    """Generated files that differ from (or are missing in) the committed stubs."""
    with tempfile.TemporaryDirectory() as tmp:
        fresh = generate(Path(tmp))
        committed = {p.name for p in (OUT_ROOT / STUB_DIR).iterdir() if p.is_file()}
        stale = [
            str(p)
            for p in fresh
            if not filecmp.cmp(Path(tmp) / p, OUT_ROOT / p, shallow=False)
            if (OUT_ROOT / p).exists()
        ]
        stale += [str(p) for p in fresh if not (OUT_ROOT / p).exists()]
        stale += [str(STUB_DIR / n) for n in committed - {p.name for p in fresh}]
    return sorted(set(stale))


def main(argv: list[str] | None = None) -> int:
    """Generate the stubs, or with --check report stale ones."""
    parser = argparse.ArgumentParser(prog="python -m priormap.protogen")
    parser.add_argument("--check", action="store_true", help="compare with the committed stubs")
    args = parser.parse_args(argv)
    if args.check:
        stale = stale_files()
        for name in stale:
            print(f"stale: {name}")
        return 1 if stale else 0
    for path in generate(OUT_ROOT):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
