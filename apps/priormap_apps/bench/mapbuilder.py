"""`priormap bench mapbuilder`: frames/s per backend, plane-sweep depth error, voxel pooling vs Open3D.

The depth error is measured against the synthetic world's ground truth; the voxel pooling is compared with
Open3D's `voxel_down_sample` on three inputs (`voxel_pooling`: time, ratio to the goal, error of the means).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from priormap.data import RING_CAMERAS
from priormap.typing import NDArrayF64
from priormap_apps.bench import voxel_pooling
from priormap_mapbuilder.consistency import ConsistencyConfig, confirming_views
from priormap_mapbuilder.drive import Chunk, Drive, DriveConfig
from priormap_mapbuilder.reconstruction.base import Reconstruction, ReconstructionBackend
from priormap_mapbuilder.reconstruction.oracle import OracleBackend, read_synthetic_depth
from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepBackend, PlaneSweepConfig

MAX_VOXEL_POINTS = 50_000_000  # about 10 GB of inputs and copies


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the benchmark."""
    parser.add_argument(
        "--world", type=Path, default=None, help="existing synthetic world (default: generate one)"
    )
    parser.add_argument("--width", type=int, default=128, help="camera width of a generated world, px")
    parser.add_argument("--frames", type=int, default=6, help="frames (one chunk) of a generated world")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--cameras", nargs="+", default=list(RING_CAMERAS))
    parser.add_argument("--planes", type=int, default=128, help="plane-sweep depth planes")
    parser.add_argument(
        "--sweep-offsets", type=int, nargs="+", default=[-2, -1, 1, 2], help="same-camera source offsets"
    )
    parser.add_argument(
        "--no-cross-camera", action="store_true", help="plane sweep without the overlapping cameras"
    )
    parser.add_argument("--frame-stride", type=int, default=1, help="every n-th timestamp of the drive")
    parser.add_argument("--max-depth-eval", type=float, default=30.0, help="depth error within this range, m")
    parser.add_argument("--voxel-points", type=int, default=2_000_000, help="points of each voxel input")
    parser.add_argument(
        "--voxel-only", action="store_true", help="only the voxel pooling (no world, no reconstruction)"
    )
    parser.add_argument("--pi3x-weights", type=Path, default=None, help="also time pi3x (local weights)")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")


def _timed(backend: ReconstructionBackend, chunk: Chunk) -> tuple[Reconstruction, float]:
    start = time.perf_counter()
    recon = backend.reconstruct(chunk)
    return recon, time.perf_counter() - start


def depth_error(
    chunk: Chunk, recon: Reconstruction, max_depth_m: float, min_confidence: float = 0.5
) -> dict[str, Any]:
    """|z - z_gt| / z_gt over ground-truth pixels within `max_depth_m`: all, confident, and consistent.

    "Consistent" pixels are the confident ones that also pass the map builder's default multi-view check
    (`consistency.ConsistencyConfig`), i.e. the points a map would store.
    """
    confirmed = confirming_views(chunk, recon, 1.0, ConsistencyConfig(min_confidence=min_confidence))
    errors: dict[str, list[NDArrayF64]] = {"all": [], "confident": [], "consistent": []}
    for view, points, conf, count in zip(
        chunk.views, recon.local_points_m, recon.confidence, confirmed, strict=True
    ):
        gt = read_synthetic_depth(view)
        near = (gt > 0) & (gt <= max_depth_m)
        err = np.abs(points[..., 2].astype(np.float64) - gt) / np.maximum(gt, 1e-6)
        confident = near & (conf >= min_confidence)
        errors["all"].append(err[near])
        errors["confident"].append(err[confident])
        errors["consistent"].append(err[confident & (count >= 1)])
    joined = {name: np.concatenate(parts) for name, parts in errors.items()}
    n_all = max(joined["all"].size, 1)
    out: dict[str, Any] = {"pixels_within_range": int(joined["all"].size)}
    for name, err in joined.items():
        out[name] = {
            "fraction": err.size / n_all,
            "median_abs_rel": float(np.median(err)) if err.size else None,
            "p90_abs_rel": float(np.percentile(err, 90)) if err.size else None,
            "within_10pct": float(np.mean(err <= 0.1)) if err.size else None,
        }
    return out


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print (and optionally write) the results."""
    if not 1 <= args.voxel_points <= MAX_VOXEL_POINTS:  # before minutes of reconstruction
        raise SystemExit(f"priormap bench mapbuilder: --voxel-points must be in [1, {MAX_VOXEL_POINTS}]")
    results: dict[str, Any] = {} if args.voxel_only else reconstruction_benchmark(args)
    results["voxel_pooling"] = [
        voxel_pooling.measure(kind, args.voxel_points) for kind in voxel_pooling.INPUTS
    ]
    text = json.dumps(results, indent=2)
    if args.json is not None:
        args.json.write_text(text + "\n")
    print(text if not args.voxel_only else "")
    print("\n".join(voxel_pooling.table(results["voxel_pooling"])))
    return 0


def reconstruction_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    """Frames/s of each reconstruction backend and the plane sweep's depth error on one chunk."""
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="pm-bench-") as tmp:
        world = args.world
        if world is None:
            from priormap_apps.world.generate import WorldConfig, generate_world

            world = Path(tmp) / "world"
            generate_world(
                WorldConfig(seed=args.seed, num_logs=1, num_frames=args.frames, width_px=args.width), world
            )
        log_dir = sorted((world / "train").iterdir())[0]
        drive = Drive(
            log_dir,
            DriveConfig(
                cameras=tuple(args.cameras),
                frames_per_chunk=args.frames,
                frame_stride=args.frame_stride,
                max_frames=args.frames,
            ),
        )
        chunk = next(drive.chunks())
        results["world"] = {
            "landscape_width_px": max(chunk.views[0].size_hw),
            "views": len(chunk.views),
            "timestamps": len(chunk.timestamps_ns),
        }
        backends: list[ReconstructionBackend] = [
            OracleBackend(),
            PlaneSweepBackend(
                PlaneSweepConfig(
                    num_planes=args.planes,
                    temporal_offsets=tuple(args.sweep_offsets),
                    cross_camera=not args.no_cross_camera,
                )
            ),
        ]
        if args.pi3x_weights is not None:
            from priormap_mapbuilder.reconstruction.pi3x import Pi3XBackend

            backends.append(Pi3XBackend.from_weights(args.pi3x_weights))
        for backend in backends:
            recon, seconds = _timed(backend, chunk)
            entry: dict[str, Any] = {
                "seconds": seconds,
                "images_per_s": len(chunk.views) / seconds,
                "timestamps_per_s": len(chunk.timestamps_ns) / seconds,
            }
            if backend.name != "oracle":
                entry["depth_error"] = depth_error(chunk, recon, args.max_depth_eval)
            else:
                entry["note"] = "oracle = ground-truth depth, an upper bound"
            results[backend.name] = entry
    return results


def main() -> int:
    """`python -m priormap_apps.bench.mapbuilder` (the same as `priormap bench mapbuilder`)."""
    parser = argparse.ArgumentParser(prog="priormap bench mapbuilder", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
