"""Points of a drive's build standing in or next to its dynamic objects, which the builder masks.

    .venv/bin/python scripts/dynamic_fringe.py WORLD BUILD.pkl [BUILD.pkl ...]

WORLD is a generated world; each BUILD.pkl is a drive's build from `priormap eval-changes --build-cache`.
For every annotated object of a dynamic category, in every frame of the drive, it counts the build's
points more than 0.2 m above the box's base that lie inside the box, or within 0.5 m of it. Those are
what masking should have removed (static things that close to a vehicle are few).
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np
from _boxes import city_boxes  # scripts/ is the import root of a script

from priormap.data.av2_reader import AV2Reader
from priormap_mapbuilder.drive import DYNAMIC_CATEGORIES

PAD_M = 0.5


def dynamic_boxes(reader: AV2Reader, log: str) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(centre, size lwh, yaw) in the city frame of every dynamic object in every frame of the log."""
    return [(c, size, yaw) for c, size, yaw, name in city_boxes(reader, log) if name in DYNAMIC_CATEGORIES]


def in_boxes(xyz: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray, float]], pad: float) -> np.ndarray:
    """(N,) points inside any box grown by `pad` (sides and top), above 0.2 m over its base."""
    hit = np.zeros(len(xyz), bool)
    for centre, (length, width, height), yaw in boxes:
        d = xyz[:, :2] - centre[:2]
        along = d @ np.array([np.cos(yaw), np.sin(yaw)])
        across = d @ np.array([-np.sin(yaw), np.cos(yaw)])
        up = xyz[:, 2] - (centre[2] - height / 2)
        inside = (np.abs(along) <= length / 2 + pad) & (np.abs(across) <= width / 2 + pad)
        hit |= inside & (up > 0.2) & (up < height + pad)
    return hit


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    world = Path(argv[0])
    reader = AV2Reader(world, "train")
    for path in argv[1:]:
        built = pickle.loads(Path(path).read_bytes())  # a build this project's eval-changes wrote
        log = built.meta.traversal_id
        xyz = np.concatenate([layer.xyz_city for layer in built.layers.values()]).astype(np.float64)
        boxes = dynamic_boxes(reader, log)
        inside, near = in_boxes(xyz, boxes, 0.0).sum(), in_boxes(xyz, boxes, PAD_M).sum()
        version = built.meta.builder_version
        print(f"{log} ({version}): {len(xyz)} voxels; in dynamic boxes {inside}, within {PAD_M} m {near}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
