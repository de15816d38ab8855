"""Entry point of the `priormap` command: dispatches to one module per command group.

Each command module exposes `register(subparsers)`, which adds its sub-commands and binds each to a
function `run(args) -> int`. Modules are imported lazily, so `priormap patch` on a vehicle does not import
torch or zarr. Bad input exits with code 2 and a runtime failure with code 1, each with one line on stderr
(`priormap_apps.cli.common.EXIT_CODES`).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

from priormap.errors import (
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    PriormapError,
)
from priormap_apps.cli.common import EXIT_CODES, DefaultsHelpFormatter, resolve_tokens

# Errors of the request itself (exit 2); any other PriormapError is a failure while running (exit 1),
# e.g. the client SDK's ServiceUnavailable for a refused connection or a timeout.
USAGE_ERRORS = (InvalidArgument, NotFound, FailedPrecondition, PermissionDenied)

# (module, help) for each command group, in the order `priormap --help` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "priormap_apps.cli.serve",
    "priormap_apps.cli.mapcmds",
    "priormap_apps.cli.compact",
    "priormap_apps.cli.bench",
    "priormap_apps.cli.world",
    "priormap_apps.cli.ingest",
    "priormap_apps.cli.train",
    "priormap_apps.cli.predict",
    "priormap_apps.cli.probe",
    "priormap_apps.cli.evaluate",
    "priormap_apps.cli.evalprior",
    "priormap_apps.cli.evalchanges",
    "priormap_apps.cli.ceiling",
    "priormap_apps.cli.view",
    "priormap_apps.cli.fleet",
    "priormap_apps.cli.demo",
    "priormap_apps.cli.ablation",
)


class _ArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line and exit code 2, and whose help shows defaults."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]  # argparse types it NoReturn
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    """The full parser; command modules that are not installed in this role are skipped."""
    parser = _ArgumentParser(
        prog="priormap",
        description=__doc__.splitlines()[0] if __doc__ else None,
        epilog=EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    subparsers = parser.add_subparsers(dest="command", required=True, parser_class=_ArgumentParser)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # the command group does not exist (yet); others are real errors
                continue
            raise
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown and not getattr(args, "passes_unknown_args", False):
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.unknown_args = unknown
    resolve_tokens(args)
    try:
        code: int = args.run(args)
    except PriormapError as exc:
        sys.stderr.write(f"priormap: error: {exc}\n")
        return 2 if isinstance(exc, USAGE_ERRORS) else 1
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    raise SystemExit(main())
