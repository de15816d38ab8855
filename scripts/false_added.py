"""Where the false "added" cells of an `eval-changes` run lie: near the drive's objects, or how far off.

    .venv/bin/python scripts/false_added.py OUT WORLD

OUT is an `eval-changes --out`, WORLD its world. A false added cell is one the detector flagged as new
occupied space more than one cell from every true change. For each, the distance to the nearest
annotated object of the drive that flagged it (its footprint, in any frame of that drive) and to that
drive's path; printed as counts per distance bin and the classes of the near objects.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
from _boxes import city_boxes  # scripts/ is the import root of a script
from scipy.spatial import cKDTree

from priormap.changes import CHANGE_CELL_M, KIND_ADDED
from priormap.data.av2_reader import AV2Reader
from priormap_apps.evaluation.changes import ChangeTruth
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore

OBJECT_BINS_M = (0.5, 1.0, 2.0, 4.0)
PATH_BIN_M = 5.0


def footprints(reader: AV2Reader, log: str) -> tuple[np.ndarray, list[str]]:
    """(P, 2) points on every annotated object's footprint in every frame (city x, y), and their classes."""
    points, names = [], []
    grid = [(a, b) for a in np.linspace(-0.5, 0.5, 5) for b in np.linspace(-0.5, 0.5, 3)]
    for centre, (length, width, _), yaw, name in city_boxes(reader, log):
        along, across = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        points += [centre[:2] + a * length * along + b * width * across for a, b in grid]
        names += [name] * len(grid)
    return np.asarray(points).reshape(-1, 2), names


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    out, world = Path(argv[0]), Path(argv[1])
    description = json.loads((world / "world.json").read_text())
    truths = [ChangeTruth.from_json(e) for e in description["changes"]]
    true = set().union(*(t.cells() for t in truths))
    near_truth = {(x + dx, y + dy) for x, y in true for dx in (-1, 0, 1) for dy in (-1, 0, 1)}
    service = MapTileService(MapStore(str(out / "map.zarr")), cache_bytes=0)
    try:
        items = service.changes(str(description.get("city_name", "SYN")))
    finally:
        service.close()
    reader = AV2Reader(world, "train")
    to_object, to_path, classes = Counter(), Counter(), Counter()
    for doc, change in items:
        flagged = (change.kinds & KIND_ADDED) != 0
        cells = [tuple(c) for c in change.cells[flagged].tolist() if tuple(c) not in near_truth]
        if not cells:
            continue
        xy = (np.asarray(cells, np.float64) + 0.5) * CHANGE_CELL_M
        points, names = footprints(reader, doc.traversal_id)
        dist, nearest = cKDTree(points).query(xy) if len(points) else (np.full(len(xy), np.inf), None)
        for d, j in zip(dist.tolist(), [] if nearest is None else nearest.tolist(), strict=False):
            to_object[
                next((f"< {b:g} m" for b in OBJECT_BINS_M if d < b), f">= {OBJECT_BINS_M[-1]:g} m")
            ] += 1
            if d < 2.0:
                classes[names[j]] += 1
        path = np.array(
            [
                reader.city_T_ego(doc.traversal_id, t).translation[:2]
                for t in reader.lidar_timestamps(doc.traversal_id)
            ]
        )
        for d in cKDTree(path).query(xy)[0].tolist():
            to_path[int(d // PATH_BIN_M) * PATH_BIN_M] += 1
    total = sum(to_object.values())
    print(f"false added cells: {total} ({total * CHANGE_CELL_M**2:g} m2)")
    print("to the nearest object of the drive:", dict(sorted(to_object.items())))
    print("classes of the objects within 2 m:", classes.most_common(8))
    print(f"to the drive's path ({PATH_BIN_M:g} m bins):", sorted(to_path.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
