"""`priormap demo`: the main job on the embedded default (local processes, local store, Zenoh on loopback).

`priormap demo` runs the whole loop (see `priormap_apps.demo`): a synthetic world, the three services, the
prior built by the map-builder worker from images alone, the shipped small model, a held-out drive
replayed with and without the prior, metrics, plots and an HTML report. `priormap demo --maptile-only`
shows the map-tile service alone in seconds: procedural layers written over gRPC, Zenoh `tile updated`
events, patches with the exclusion rules over gRPC, REST and Zenoh.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `demo` command."""
    demo = subparsers.add_parser("demo", help="run the end-to-end demo on the embedded default")
    demo.add_argument("--workdir", default="./data/demo", help="where the demo's files go")
    demo.add_argument("--fresh", action="store_true", help="render the world again (ignore the cached one)")
    demo.add_argument(
        "--checkpoint", type=Path, default=None, help="perception checkpoint (default: the shipped one)"
    )
    demo.add_argument("--maptile-only", action="store_true", help="only the map-tile service showcase")
    demo.add_argument("--keep", action="store_true", help="--maptile-only: keep an existing store")
    demo.set_defaults(run=_dispatch)


def _dispatch(args: argparse.Namespace) -> int:
    if args.maptile_only:
        from priormap_apps.demo_maptile import run_maptile_showcase

        return run_maptile_showcase(Path(args.workdir), keep=args.keep)
    import dataclasses

    from priormap_apps.demo import DemoConfig, run_demo

    config = DemoConfig(workdir=Path(args.workdir), fresh=args.fresh)
    if args.checkpoint is not None:
        config = dataclasses.replace(config, checkpoint=args.checkpoint)
    return run_demo(config)
