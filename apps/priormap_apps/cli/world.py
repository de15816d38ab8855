"""`priormap world`: generate a synthetic multi-traversal world in the AV2 layout, and picture it."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `world` command group with `generate` and `show`."""
    world = subparsers.add_parser("world", help="synthetic multi-traversal world (AV2 sensor layout)")
    sub = world.add_subparsers(dest="world_command", required=True, parser_class=type(world))

    gen = sub.add_parser("generate", help="write a synthetic world")
    gen.add_argument("--out", type=Path, required=True, help="output directory (absent or empty)")
    gen.add_argument("--seed", type=int, default=0, help="world seed (same seed, same bytes)")
    gen.add_argument("--num-logs", type=int, default=4, help="number of traversals")
    gen.add_argument("--frames", type=int, default=150, help="frames per traversal")
    gen.add_argument("--width", type=int, default=320, help="width of the landscape cameras in px")
    gen.add_argument("--height", type=int, default=0, help="their height in px (0: AV2 aspect ratio)")
    gen.add_argument("--num-val-logs", type=int, default=0, help="how many of the last logs go to split val")
    gen.add_argument("--frame-rate", type=float, default=10.0, help="synchronized frame rate in Hz")
    gen.add_argument("--density", type=float, default=1.0, help="multiplier of dynamic objects")
    gen.add_argument(
        "--streets",
        type=int,
        nargs=2,
        default=(4, 4),
        metavar=("NX", "NY"),
        help="streets along y and along x",
    )
    gen.add_argument(
        "--only-logs",
        type=int,
        nargs="+",
        default=None,
        metavar="I",
        help="write only these log indices (each byte for byte the log of the whole world)",
    )
    gen.add_argument(
        "--changes",
        action="store_true",
        help="schedule changes between drives (lane barrier, removed divider, new fence or building, "
        "transient parked row), listed with their ground truth in world.json",
    )
    gen.add_argument("--workers", type=int, default=2, help="rendering processes")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing world in --out")
    gen.set_defaults(run=run_generate)

    show = sub.add_parser("show", help="bird's-eye PNG of a world and a camera mosaic of one frame")
    show.add_argument("--world", type=Path, required=True, help="directory written by `world generate`")
    show.add_argument("--out", type=Path, required=True, help="bird's-eye PNG (mosaic: <stem>_cameras.png)")
    show.add_argument("--log", default=None, help="log index or id (default 0)")
    show.add_argument("--frame", type=int, default=0, help="frame index in that log")
    show.set_defaults(run=run_show)


def run_generate(args: argparse.Namespace) -> int:
    """Generate the world described by the arguments."""
    from tqdm import tqdm

    from priormap.errors import InvalidArgument
    from priormap_apps.world.city import CityConfig
    from priormap_apps.world.generate import WorldConfig, generate_world

    if args.out.suffix.lower() in (".png", ".json"):
        raise InvalidArgument("out", f"expected a directory, got {args.out}")
    cfg = WorldConfig(
        seed=args.seed,
        num_logs=args.num_logs,
        num_frames=args.frames,
        width_px=args.width,
        height_px=args.height,
        val_logs=args.num_val_logs,
        frame_rate_hz=args.frame_rate,
        density=args.density,
        city=CityConfig(num_x_streets=args.streets[0], num_y_streets=args.streets[1]),
        changes=args.changes,
    )
    logs = cfg.num_logs if args.only_logs is None else len(args.only_logs)
    with tqdm(total=logs * cfg.num_frames, unit="frame", desc="world") as bar:
        desc = generate_world(
            cfg,
            args.out,
            workers=args.workers,
            overwrite=args.overwrite,
            progress=bar.update,
            only_logs=args.only_logs,
        )
    print(f"wrote {len(desc['logs'])} logs of {cfg.num_frames} frames to {args.out}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    """Render the pictures of a world."""
    from priormap_apps.world.show import show_world

    bev, cams = show_world(args.world, args.out, args.log, args.frame)
    print(f"wrote {bev} and {cams}")
    return 0
