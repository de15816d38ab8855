"""Where a change's new surface is lost: each stage of the detector's "added" test, for one drive.

    .venv/bin/python scripts/added_stages.py WORLD BUILDS CHANGE_ID

WORLD is a world with scheduled changes, BUILDS an `eval-changes --build-cache` directory of its drives,
CHANGE_ID a change of `world.json` (e.g. building-0). The drive judged is the first that saw the change;
its prior is the union of the builds of every drive before it, in the tiles it saw (uncompacted, so a
little denser than the store the run had). Printed: the drive's points inside the change's footprint,
how many pass each stage of `clear_points` and `visibility`, and their heights (only a surface below
the cameras can stand in front of prior ground: a ray that meets it going up meets no ground behind).
"""

from __future__ import annotations

import json
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from priormap.changes import cells_of
from priormap_mapbuilder.changes import (
    ChangeConfig,
    PriorPoints,
    _cell_ids,
    _cell_min_z,
    _road_ground,
    clear_points,
    merge_layers,
    visibility,
)

CAMERA_HEIGHT_M = 1.4  # about the rig's cameras above the ground


def load_build(builds: Path, log_id: str) -> Any:
    """The cached build of a drive (None when it was not built)."""
    found = sorted(builds.glob(f"{log_id}-*.pkl"))
    return pickle.loads(found[0].read_bytes()) if found else None


def prior_before(world: dict[str, Any], builds: Path, log_id: str, tiles: set[Any]) -> PriorPoints:
    """The union of the builds of the drives before `log_id`, in `tiles`."""
    logs = sorted(world["logs"], key=lambda entry: entry["start_timestamp_ns"])
    order = [entry["log_id"] for entry in logs]
    columns, sources = [], []
    for earlier in order[: order.index(log_id)]:
        build = load_build(builds, earlier)
        for tile, layer in build.layers.items() if build is not None else ():
            if tile in tiles:
                columns.append({"xyz_city": layer.xyz_city, "rgb": layer.rgb})
                sources.append(earlier)
    return PriorPoints.from_layers(columns, sources)


def main(world_dir: Path, builds: Path, change_id: str) -> None:
    world = json.loads((world_dir / "world.json").read_text())
    change = next(c for c in world["changes"] if c["change_id"] == change_id)
    region = np.array(change["region_xy_m"])
    (x0, y0), (x1, y1) = region.min(axis=0), region.max(axis=0)
    start = {entry["log_id"]: entry["start_timestamp_ns"] for entry in world["logs"]}
    first = min(change["logs_changed"], key=start.__getitem__)
    drive = load_build(builds, first)
    prior = prior_before(world, builds, first, set(drive.layers))
    cfg = ChangeConfig()
    new = merge_layers(list(drive.layers.values()))
    cams = np.stack([v.cam_T_city.inverse().translation for v in drive.views])
    ground = _road_ground(prior.xyz_city, cams, cfg)
    xyz = new.xyz_city.astype(np.float64)
    inside = (xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)
    tree = cKDTree(prior.xyz_city)
    dist, _ = tree.query(xyz[inside], k=1, distance_upper_bound=cfg.clearance_m)
    floor_ids, _ = _cell_min_z(prior.xyz_city[ground])
    ids = _cell_ids(cells_of(xyz[inside]))
    pos = np.clip(np.searchsorted(floor_ids, ids), 0, len(floor_ids) - 1)
    seen = floor_ids[pos] == ids
    candidates = np.flatnonzero(clear_points(prior, ground, new, tree, cfg) & inside)
    _, views = visibility(prior.xyz_city, ground, xyz[candidates], drive.views, cfg)
    z = xyz[inside, 2]
    print(f"{change_id}: first drive after it {first}, prior of {len(prior.xyz_city)} points")
    print(f"  footprint points {inside.sum()}, below the cameras {(z < CAMERA_HEIGHT_M).sum()}")
    print(f"  clear of the prior {np.isfinite(dist).__invert__().sum()}, over prior ground {seen.sum()}")
    print(
        f"  candidates (all of clear_points) {len(candidates)}, below the cameras "
        f"{(xyz[candidates, 2] < CAMERA_HEIGHT_M).sum()}"
    )
    print(
        f"  in front of prior ground in >= {cfg.min_through_views} views "
        f"{(views.occludes >= cfg.min_through_views).sum()}, added {views.added(cfg).sum()}"
    )
    print(
        "  candidate heights (5/25/50/75/95 %):",
        np.percentile(xyz[candidates, 2], [5, 25, 50, 75, 95]).round(1),
    )


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3])
