"""The map as files other tools read: PCD tiles for Autoware's map loader, PLY for CloudCompare / Open3D.

Points come from a running map-tile service, one patch per tile, so an export holds what a vehicle
would be served: every traversal's points merged into voxels (`voxel_m`, the map's 0.2 m by default;
0 keeps every layer's points) and without the points a later drive contradicted. Coordinates stay
in the city frame.

Autoware's divided point-cloud map is a directory of PCD files cut by lines parallel to the axes into
equal cells, with `pointcloud_map_metadata.yaml` naming each file's lower corner and the cell size
(`x_resolution`, `y_resolution`). Cells here are the map's 50 m tiles or an even division of them
(`cell_m`; Autoware suggests cells of about 20 m).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap.mapformat import TILE_SIZE_M, TileKey
from priormap.retrieval import PatchQuery
from priormap.typing import NDArrayAny
from priormap_client import MapTileClient

ExportFormat = Literal["pcd", "ply"]
METADATA_NAME = "pointcloud_map_metadata.yaml"
DEFAULT_VOXEL_M = 0.2


@dataclass(frozen=True, eq=False)
class CloudPoints:
    """Points in the city frame with their colour and confidence."""

    xyz: NDArrayAny  # (N, 3) float64
    rgb: NDArrayAny  # (N, 3) uint8
    confidence: NDArrayAny  # (N,) float32

    @property
    def count(self) -> int:
        """Number of points."""
        return int(self.xyz.shape[0])

    def select(self, keep: NDArrayAny) -> CloudPoints:
        """The points where `keep` is true."""
        return CloudPoints(self.xyz[keep], self.rgb[keep], self.confidence[keep])

    @staticmethod
    def concat(parts: Sequence[CloudPoints]) -> CloudPoints:
        """All parts as one cloud (an empty cloud for none)."""
        if not parts:
            return CloudPoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32))
        return CloudPoints(
            np.concatenate([p.xyz for p in parts]),
            np.concatenate([p.rgb for p in parts]),
            np.concatenate([p.confidence for p in parts]),
        )


@dataclass(frozen=True)
class Region:
    """An axis-aligned rectangle of the city frame, [x_min, x_max) x [y_min, y_max), in metres."""

    x_min: float
    y_min: float
    x_max: float
    y_max: float

    def __post_init__(self) -> None:
        values = (self.x_min, self.y_min, self.x_max, self.y_max)
        if not all(math.isfinite(v) for v in values):
            raise InvalidArgument("region", f"{values} must be finite")
        if self.x_max <= self.x_min or self.y_max <= self.y_min:
            raise InvalidArgument("region", f"{values}: the maximum must exceed the minimum on each axis")

    def tiles(self, city: str) -> list[TileKey]:
        """The tiles the region reaches."""
        xs = range(math.floor(self.x_min / TILE_SIZE_M), math.ceil(self.x_max / TILE_SIZE_M))
        ys = range(math.floor(self.y_min / TILE_SIZE_M), math.ceil(self.y_max / TILE_SIZE_M))
        return [TileKey(city, tx, ty) for tx in xs for ty in ys]

    def contains(self, xyz: NDArrayAny) -> NDArrayAny:
        """Which points lie inside."""
        x, y = xyz[:, 0], xyz[:, 1]
        return (x >= self.x_min) & (x < self.x_max) & (y >= self.y_min) & (y < self.y_max)


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote."""

    files: tuple[Path, ...]
    points: int
    tiles: int


def tile_points(client: MapTileClient, tile: TileKey, voxel_m: float) -> CloudPoints:
    """The points of one tile as the service serves them, merged into voxels of `voxel_m` (0: none)."""
    x0, y0, x1, y1 = tile.bounds_m
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    query = PatchQuery(
        city=tile.city,
        city_T_ego=SE3.from_yaw(0.0, centre),
        range_m=TILE_SIZE_M / 2,
        exclude_window_s=0.0,
        merge_voxel_m=voxel_m,
        columns=("xyz_ego", "confidence", "rgb"),
    )
    columns = client.get_patch(query).columns
    xyz = columns["xyz_ego"].astype(np.float64) + centre
    cloud = CloudPoints(xyz, columns["rgb"], columns["confidence"].astype(np.float32))
    # The square is closed; the tile is half-open, so a point on an edge belongs to one tile only.
    return cloud.select(Region(x0, y0, x1, y1).contains(xyz))


def cell_origins(tile: TileKey, cell_m: float) -> list[tuple[float, float]]:
    """Lower corners of the cells of `cell_m` that divide a tile."""
    per_side = check_cell(cell_m)
    x0, y0, _, _ = tile.bounds_m
    return [(x0 + i * cell_m, y0 + j * cell_m) for i in range(per_side) for j in range(per_side)]


def check_cell(cell_m: float) -> int:
    """Cells per tile side; `cell_m` must divide the tile evenly."""
    per_side = TILE_SIZE_M / cell_m if cell_m > 0 else math.inf
    if not math.isfinite(per_side) or abs(per_side - round(per_side)) > 1e-9:
        raise InvalidArgument("cell_m", f"{cell_m} m does not divide a {TILE_SIZE_M:g} m tile evenly")
    return round(per_side)


def write_pcd(path: Path, cloud: CloudPoints) -> None:
    """A binary PCD v0.7 file: x y z (float32), rgb (PCL's packed float) and confidence."""
    packed = (
        (cloud.rgb[:, 0].astype(np.uint32) << 16)
        | (cloud.rgb[:, 1].astype(np.uint32) << 8)
        | cloud.rgb[:, 2].astype(np.uint32)
    )
    rows = np.empty(
        cloud.count, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4"), ("c", "<f4")]
    )
    rows["x"], rows["y"], rows["z"] = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    rows["rgb"], rows["c"] = packed, cloud.confidence
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        "FIELDS x y z rgb confidence\n"
        "SIZE 4 4 4 4 4\n"
        "TYPE F F F F F\n"
        "COUNT 1 1 1 1 1\n"
        f"WIDTH {cloud.count}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {cloud.count}\n"
        "DATA binary\n"
    )
    path.write_bytes(header.encode("ascii") + rows.tobytes())


def write_ply(path: Path, cloud: CloudPoints) -> None:
    """A binary little-endian PLY file: x y z (float64), red green blue (uchar) and confidence."""
    rows = np.empty(
        cloud.count,
        dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1"), ("c", "<f4")],
    )
    rows["x"], rows["y"], rows["z"] = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    rows["r"], rows["g"], rows["b"] = cloud.rgb[:, 0], cloud.rgb[:, 1], cloud.rgb[:, 2]
    rows["c"] = cloud.confidence
    header = (
        "ply\n"
        "format binary_little_endian 1.0\n"
        "comment priormap prior map, city frame, metres\n"
        f"element vertex {cloud.count}\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "property float confidence\n"
        "end_header\n"
    )
    path.write_bytes(header.encode("ascii") + rows.tobytes())


def write_metadata(path: Path, cell_m: float, origins: Iterable[tuple[str, float, float]]) -> None:
    """Autoware's `pointcloud_map_metadata.yaml`: the cell size and each file's lower corner."""
    lines = [f"x_resolution: {cell_m:g}", f"y_resolution: {cell_m:g}"]
    lines += [f"{name}: [{x:g}, {y:g}]" for name, x, y in origins]
    path.write_text("\n".join(lines) + "\n")


def export_map(
    client: MapTileClient,
    city: str,
    tiles: Sequence[TileKey],
    out: Path,
    fmt: ExportFormat,
    *,
    region: Region | None = None,
    voxel_m: float = DEFAULT_VOXEL_M,
    cell_m: float = TILE_SIZE_M,
) -> ExportSummary:
    """Write `tiles` (cropped to `region` when given) under `out`.

    PCD: one file per non-empty cell and Autoware's metadata file; PLY: one file, `<city>.ply`.
    """
    check_cell(cell_m)
    if fmt not in ("pcd", "ply"):
        raise InvalidArgument("format", f"{fmt!r} is not pcd or ply")
    out.mkdir(parents=True, exist_ok=True)
    clouds = []
    for tile in tiles:
        cloud = tile_points(client, tile, voxel_m)
        clouds.append((tile, cloud if region is None else cloud.select(region.contains(cloud.xyz))))
    if fmt == "ply":
        path = out / f"{city}.ply"
        merged = CloudPoints.concat([cloud for _, cloud in clouds])
        write_ply(path, merged)
        return ExportSummary((path,), merged.count, len(tiles))
    return _write_cells(out, clouds, cell_m)


def _write_cells(out: Path, clouds: Sequence[tuple[TileKey, CloudPoints]], cell_m: float) -> ExportSummary:
    """One PCD file per non-empty cell, and the metadata naming them."""
    written, origins, points = [], [], 0
    for tile, cloud in clouds:
        for x0, y0 in cell_origins(tile, cell_m):
            cell = cloud.select(Region(x0, y0, x0 + cell_m, y0 + cell_m).contains(cloud.xyz))
            if not cell.count:
                continue
            name = f"{tile.city}_{x0:g}_{y0:g}.pcd"
            write_pcd(out / name, cell)
            written.append(out / name)
            origins.append((name, x0, y0))
            points += cell.count
    write_metadata(out / METADATA_NAME, cell_m, origins)
    return ExportSummary((*written, out / METADATA_NAME), points, len(clouds))
