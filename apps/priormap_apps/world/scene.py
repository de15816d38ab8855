"""Scene primitives of the synthetic world: semantic classes, surface materials and oriented boxes.

Everything above the ground is a set of yaw-oriented boxes (buildings, curbs, poles, signs, bollards,
trees, vehicle bodies and cabins, pedestrians); the ground is the plane z = 0, textured from a ground
material raster (asphalt, paint, crossing stripes, sidewalk, grass).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF64, NDArrayI64

# Semantic class id -> name, written to world.json and used in synthetic/semantic/*.png.
CLASS_NAMES: dict[int, str] = {
    0: "sky",
    1: "road",
    2: "lane_marking",
    3: "crosswalk",
    4: "sidewalk",
    5: "curb",
    6: "terrain",
    7: "building",
    8: "pole",
    9: "traffic_sign",
    10: "bollard",
    11: "vegetation",
    12: "vehicle",
    13: "bus",
    14: "pedestrian",
    15: "cyclist",
}
# Classes only scheduled changes use (`WorldConfig.changes`): world.json lists them only then, so the table
# of a world without changes stays as it was.
CHANGE_CLASS_NAMES: dict[int, str] = {16: "construction", 17: "fence"}
CLASS_ID: dict[str, int] = {name: i for i, name in {**CLASS_NAMES, **CHANGE_CLASS_NAMES}.items()}

# Ground materials (values of the ground raster), each with its semantic class.
GM_TERRAIN = 0
GM_ASPHALT = 1
GM_PAINT_WHITE = 2
GM_PAINT_YELLOW = 3
GM_CROSSWALK = 4
GM_SIDEWALK = 5
GROUND_MATERIAL_CLASS: tuple[int, ...] = (
    CLASS_ID["terrain"],
    CLASS_ID["road"],
    CLASS_ID["lane_marking"],
    CLASS_ID["lane_marking"],
    CLASS_ID["crosswalk"],
    CLASS_ID["sidewalk"],
)

# Box materials: which procedural texture a box face gets.
MAT_FACADE = 0
MAT_CONCRETE = 1
MAT_METAL = 2
MAT_SIGN = 3
MAT_FOLIAGE = 4
MAT_BARK = 5
MAT_CAR_BODY = 6
MAT_CAR_CABIN = 7
MAT_BUS = 8
MAT_CLOTH = 9
MAT_SKIN = 10
MAT_BOLLARD = 11
NUM_MATERIALS = 12


@dataclass(frozen=True, eq=False)
class BoxSet:
    """B yaw-oriented boxes in the city frame.

    Attributes:
        center_m: (B, 3) box centres.
        half_m: (B, 3) half extents along the box's own x (length), y (width), z (height).
        yaw_rad: (B,) heading of the box's x axis about +z.
        material: (B,) one of the `MAT_*` ids.
        semantic: (B,) semantic class id.
        color: (B, 3) base RGB in [0, 1].
        seed: (B,) texture seed.
        object_id: (B,) id of the object the box belongs to (several boxes may share one).
    """

    center_m: NDArrayF64
    half_m: NDArrayF64
    yaw_rad: NDArrayF64
    material: NDArrayI64
    semantic: NDArrayI64
    color: NDArrayF64
    seed: NDArrayI64
    object_id: NDArrayI64

    def __post_init__(self) -> None:
        n = self.center_m.shape[0]
        shapes = {
            "center_m": (self.center_m, (n, 3)),
            "half_m": (self.half_m, (n, 3)),
            "yaw_rad": (self.yaw_rad, (n,)),
            "material": (self.material, (n,)),
            "semantic": (self.semantic, (n,)),
            "color": (self.color, (n, 3)),
            "seed": (self.seed, (n,)),
            "object_id": (self.object_id, (n,)),
        }
        for name, (arr, shape) in shapes.items():
            if arr.shape != shape:
                raise InvalidArgument(f"boxes.{name}", f"expected shape {shape}, got {arr.shape}")
        if np.any(self.half_m <= 0):
            raise InvalidArgument("boxes.half_m", "half extents must be positive")

    def __len__(self) -> int:
        return int(self.center_m.shape[0])

    @staticmethod
    def empty() -> BoxSet:
        """A set with no boxes."""
        return BoxSet(
            np.zeros((0, 3)),
            np.ones((0, 3)),
            np.zeros(0),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
        )

    def select(self, mask: NDArrayI64 | np.ndarray) -> BoxSet:
        """The boxes picked by a boolean mask or an index array."""
        return BoxSet(
            self.center_m[mask],
            self.half_m[mask],
            self.yaw_rad[mask],
            self.material[mask],
            self.semantic[mask],
            self.color[mask],
            self.seed[mask],
            self.object_id[mask],
        )

    @staticmethod
    def concat(sets: list[BoxSet]) -> BoxSet:
        """All boxes of `sets`, in order."""
        if not sets:
            return BoxSet.empty()
        return BoxSet(
            np.concatenate([s.center_m for s in sets]),
            np.concatenate([s.half_m for s in sets]),
            np.concatenate([s.yaw_rad for s in sets]),
            np.concatenate([s.material for s in sets]),
            np.concatenate([s.semantic for s in sets]),
            np.concatenate([s.color for s in sets]),
            np.concatenate([s.seed for s in sets]),
            np.concatenate([s.object_id for s in sets]),
        )


class BoxBuilder:
    """Accumulates boxes one at a time, then freezes them into a `BoxSet`."""

    def __init__(self) -> None:
        self._rows: list[tuple[float, ...]] = []

    def add(
        self,
        center_m: tuple[float, float, float],
        size_m: tuple[float, float, float],
        yaw_rad: float,
        material: int,
        semantic: int,
        color: tuple[float, float, float],
        seed: int,
        object_id: int,
    ) -> None:
        """Add one box given its centre, full size (length, width, height) and yaw."""
        self._rows.append(
            (
                *center_m,
                size_m[0] / 2,
                size_m[1] / 2,
                size_m[2] / 2,
                yaw_rad,
                material,
                semantic,
                *color,
                seed,
                object_id,
            )
        )

    def build(self) -> BoxSet:
        """The boxes added so far."""
        if not self._rows:
            return BoxSet.empty()
        a = np.array(self._rows, dtype=np.float64)
        return BoxSet(
            center_m=a[:, 0:3].copy(),
            half_m=a[:, 3:6].copy(),
            yaw_rad=a[:, 6].copy(),
            material=a[:, 7].astype(np.int64),
            semantic=a[:, 8].astype(np.int64),
            color=a[:, 9:12].copy(),
            seed=a[:, 12].astype(np.int64),
            object_id=a[:, 13].astype(np.int64),
        )
