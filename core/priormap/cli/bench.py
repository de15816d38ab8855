"""`priormap bench <part>`: benchmark commands (the source of every speed figure in the README)."""

from __future__ import annotations

import argparse
import importlib
from typing import Any

# part -> (module with add_arguments(parser) and run(args), help)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "maptile": ("priormap_maptile.bench", "patch latency, bytes and throughput of the map-tile service"),
    "world": ("priormap.world.bench", "synthetic world generation speed (images per second)"),
    "mapbuilder": ("priormap_mapbuilder.bench", "map-builder frames per second and depth error"),
    "model": ("priormap_perception.bench", "perception model latency and peak memory"),
}


def register(subparsers: Any) -> None:
    """Add the `bench` command group; a part whose module is absent in this install is not offered."""
    bench = subparsers.add_parser("bench", help="run a benchmark")
    parts = bench.add_subparsers(dest="part", required=True, parser_class=type(bench))
    for name, (module_name, help_text) in BENCHMARKS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError:
            continue
        parser = parts.add_parser(name, help=help_text)
        module.add_arguments(parser)
        parser.set_defaults(run=_runner(module_name))


def _runner(module_name: str) -> Any:
    def run(args: argparse.Namespace) -> int:
        result: int = importlib.import_module(module_name).run(args)
        return result

    return run
