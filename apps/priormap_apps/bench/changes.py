"""Change detection's visibility test: seconds per drive as the prior grows, culled against uncull.

A straight street 400 m long: the prior is its ground and two facades at 0.2 m spacing, repeated
`--layers` times (one layer per earlier drive, as between two compactions); the new drive drives its
middle at 10 m/s with the AV2 ring cameras at 192 px, every 0.2 s. Every view sees 50 m deep, beyond
the 30 m within which a view counts as evidence, so every point it holds is seen through. Two paths
per prior size:

- `culled`: `visibility` as the map builder runs it (each view gets the points of the ground cells its
  footprint meets, `view_cull.PointCells`);
- `in reach`: the same test projecting every point within reach of each camera (the path before the
  cull), kept here as the reference; the two must agree point for point.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from priormap.typing import NDArrayF64
from priormap_apps.world.sensors import build_rig, landscape_height_px
from priormap_mapbuilder.changes import ChangeConfig, ViewDepth, _project, view_depth, visibility

SPACING_M = 0.2
STREET_M = (400.0, 24.0)  # length, width between the facades
FACADE_M = 8.0


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's flags."""
    parser.add_argument(
        "--layers", type=_positive, nargs="+", default=[1, 4, 8], help="prior layers (drives)"
    )
    parser.add_argument("--frames", type=_positive, default=20, help="frames of the new drive")
    parser.add_argument("--out", default="", help="also write the rows to this JSON file")


def street_prior(layers: int) -> tuple[NDArrayF64, np.ndarray]:
    """(N, 3) prior points and (N,) ground mask: the street's ground and facades, `layers` times."""
    length, width = STREET_M
    x = np.arange(-length / 2, length / 2, SPACING_M)
    gx, gy = np.meshgrid(x, np.arange(-width / 2, width / 2, SPACING_M), indexing="ij")
    ground = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    fx, fz = np.meshgrid(x, np.arange(0.0, FACADE_M, SPACING_M), indexing="ij")
    facades = [
        np.stack([fx.ravel(), np.full(fx.size, side * width / 2), fz.ravel()], axis=1) for side in (-1, 1)
    ]
    one = np.concatenate([ground, *facades])
    is_ground = np.concatenate([np.ones(len(ground), bool), np.zeros(2 * fx.size, bool)])
    rng = np.random.default_rng(0)
    xyz = np.concatenate([one + rng.normal(0, 0.02, one.shape) for _ in range(layers)])
    return xyz, np.tile(is_ground, layers)


def drive_views(frames: int) -> list[ViewDepth]:
    """The ring cameras along the street's centre line, every pixel 50 m deep."""
    from priormap.geometry import SE3

    rig = build_rig(192, landscape_height_px(192))
    views = []
    for f in range(frames):
        city_T_ego = SE3(np.eye(3), np.array([-0.5 * frames * 2.0 + 2.0 * f, 0.0, 0.0]))
        for cam in rig:
            city_T_cam = city_T_ego @ cam.ego_T_cam
            k = cam.intrinsics
            depth = np.full((k.height_px, k.width_px), 50.0)
            views.append(view_depth(city_T_cam, k, depth, np.ones(depth.shape, bool), 96))
    return views


def _seen_through_in_reach(prior: NDArrayF64, views: list[ViewDepth], cfg: ChangeConfig) -> np.ndarray:
    """The prior half of `visibility`, projecting every point within reach of each camera."""
    through = np.zeros(len(prior), np.int32)
    confirmed = np.zeros(len(prior), np.int32)
    r = cfg.background_depth_m
    for view in views:
        c = view.cam_T_city.inverse().translation
        near = (prior[:, 0] >= c[0] - r) & (prior[:, 0] < c[0] + r) & (np.abs(prior[:, 1] - c[1]) <= r)
        idx = np.flatnonzero(near)
        hit, _, depth_at, z = _project(view, prior[idx], r)
        tol = cfg.margin_m + cfg.rel_margin * z
        tested = z <= cfg.max_depth_m
        through[idx[hit[tested]]] += (depth_at > z + tol)[tested]
        confirmed[idx[hit[tested]]] += (np.abs(depth_at - z) <= tol)[tested]
    seen: np.ndarray = (through >= cfg.min_through_views) & (confirmed == 0)
    return seen


def measure(layers: int, frames: int) -> dict[str, Any]:
    """One row: prior size, views, seconds of both paths, and whether they agree."""
    prior, ground = street_prior(layers)
    views = drive_views(frames)
    cfg = ChangeConfig()
    start = time.perf_counter()
    culled, _ = visibility(prior, ground, np.zeros((0, 3)), views, cfg)
    culled_s = time.perf_counter() - start
    start = time.perf_counter()
    reference = _seen_through_in_reach(prior, views, cfg)
    reach_s = time.perf_counter() - start
    return {
        "layers": layers,
        "prior_points": len(prior),
        "views": len(views),
        "culled_s": round(culled_s, 3),
        "in_reach_s": round(reach_s, 3),
        "speedup": round(reach_s / max(culled_s, 1e-9), 2),
        "seen_through": int(culled.sum()),
        "agree": bool(np.array_equal(culled, reference)),
    }


def run(args: argparse.Namespace) -> int:
    """Print one row per prior size (and write them with --out); exit 1 if the paths disagree."""
    rows = []
    print(
        "| layers | prior points (M) | views | culled (s) | in reach (s) | speed-up | agree |"
    )  # CLI output
    print("| ---: | ---: | ---: | ---: | ---: | ---: | --- |")  # CLI output
    for layers in args.layers:
        row = measure(layers, args.frames)
        rows.append(row)
        print(  # CLI output
            f"| {layers} | {row['prior_points'] / 1e6:.2f} | {row['views']} | {row['culled_s']:.2f} | "
            f"{row['in_reach_s']:.2f} | {row['speedup']:.1f}x | {row['agree']} |"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0 if all(r["agree"] for r in rows) else 1
