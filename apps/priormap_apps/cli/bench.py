"""`priormap bench <part>`: benchmark commands (the source of every speed figure in the README)."""

from __future__ import annotations

import argparse
import importlib
from typing import Any

# part -> (module with add_arguments(parser) and run(args), help)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "maptile": ("priormap_apps.bench.maptile", "patch latency, bytes and throughput of the map-tile service"),
    "world": ("priormap_apps.bench.world", "synthetic world generation speed (images per second)"),
    "mapbuilder": ("priormap_apps.bench.mapbuilder", "map-builder frames per second and depth error"),
    "model": ("priormap_apps.bench.perception", "perception model latency and peak memory"),
    "changes": (
        "priormap_apps.bench.changes",
        "change detection's visibility test: seconds per drive as the prior grows, culled and not",
    ),
    "depth": (
        "priormap_apps.bench.data",
        "sparse-depth cache: CPU seconds per sample read, uncached, cold and warm",
    ),
}


def register(subparsers: Any) -> None:
    """Add the `bench` command group.

    A part's module (and with it torch or zarr) is imported only when that part runs: the part's
    arguments are left unparsed by the top-level parser and handed to the module's own parser.
    """
    bench = subparsers.add_parser("bench", help="run a benchmark")
    parts = bench.add_subparsers(dest="part", required=True, parser_class=type(bench))
    for name, (module_name, help_text) in BENCHMARKS.items():
        parser = parts.add_parser(name, help=help_text, add_help=False)
        parser.set_defaults(run=_runner(name, module_name), passes_unknown_args=True)


def _runner(name: str, module_name: str) -> Any:
    def run(args: argparse.Namespace) -> int:
        from priormap.errors import InvalidArgument

        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            raise InvalidArgument(
                "bench", f"{name} needs a role extra that is not installed ({exc.name})"
            ) from exc
        parser = argparse.ArgumentParser(prog=f"priormap bench {name}", description=BENCHMARKS[name][1])
        module.add_arguments(parser)
        result: int = module.run(parser.parse_args(args.unknown_args))
        return result

    return run
