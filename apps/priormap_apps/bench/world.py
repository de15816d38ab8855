"""Benchmark of world generation: renders a small world and reports camera images per second."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `priormap bench world`."""
    parser.add_argument("--num-logs", type=int, default=2, help="traversals to generate")
    parser.add_argument("--frames", type=int, default=10, help="frames per traversal")
    parser.add_argument("--width", type=int, default=320, help="width of the landscape cameras in px")
    parser.add_argument("--workers", type=int, default=2, help="rendering processes")
    parser.add_argument("--seed", type=int, default=0, help="world seed")
    parser.add_argument("--json", type=Path, default=None, help="also write the result to this JSON file")


def run(args: argparse.Namespace) -> int:
    """Generate the world into a temporary directory and print images/s as JSON and as a table."""
    from priormap_apps.world.generate import WorldConfig, generate_world
    from priormap_apps.world.sensors import RING_CAMERAS

    cfg = WorldConfig(seed=args.seed, num_logs=args.num_logs, num_frames=args.frames, width_px=args.width)
    with tempfile.TemporaryDirectory(prefix="priormap-bench-world-") as tmp:
        start = time.perf_counter()
        generate_world(cfg, Path(tmp) / "world", workers=args.workers)
        seconds = time.perf_counter() - start
        size_mb = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file()) / 1e6
    frames = cfg.num_logs * cfg.num_frames
    images = frames * len(RING_CAMERAS)
    result = {
        "benchmark": "world",
        "logs": cfg.num_logs,
        "frames": frames,
        "images": images,
        "width_px": cfg.width_px,
        "height_px": cfg.image_height_px,
        "workers": args.workers,
        "seconds": round(seconds, 3),
        "frames_per_s": round(frames / seconds, 3),
        "images_per_s": round(images / seconds, 3),
        "output_mb": round(size_mb, 2),
    }
    print(json.dumps(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{'metric':<14}{'value':>12}")
    for key in ("frames", "images", "seconds", "frames_per_s", "images_per_s", "output_mb"):
        print(f"{key:<14}{result[key]:>12}")
    return 0
