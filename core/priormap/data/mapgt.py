"""Vectorised map ground truth from an AV2 `log_map_archive_*.json`, StreamMapNet/MapTracker protocol.

Follows `reference/perception.md` §3.2 (classes, region, points) and §3.4 (derivation) step by step; each
function names the step it implements. Geometry is built with shapely in the ego frame (AV2: x forward,
y left), the region being x in [-30, 30] m, y in [-15, 15] m by default.

Notation:
    P: number of map elements of a sample.
    K: number of points per element after resampling (20 by default).
    V: number of vertices of an input polyline.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from av2.map.map_api import ArgoverseStaticMap
from shapely import ops
from shapely.geometry import LinearRing, LineString, MultiLineString, Polygon, box
from shapely.geometry.base import BaseGeometry

from priormap.data.samples import MAP_CLASSES, MapPolylines
from priormap.errors import InvalidArgument, NotFound
from priormap.geometry import SE3
from priormap.typing import NDArrayF32, NDArrayF64

REQUIRED_MAP_LAYERS = ("lane_segments", "drivable_areas", "pedestrian_crossings")
IGNORED_MARK_TYPES = frozenset({"NONE", "UNKNOWN"})
OVERLAP_BUFFER_M = 0.3
OVERLAP_FRACTION = 0.2
CONNECT_EPS_M = 0.1
BOUNDARY_SHRINK_M = 0.2


@dataclass(frozen=True)
class MapGTConfig:
    """Region and sampling of the map ground truth.

    Attributes:
        roi_x_m: extent along ego x (forward), centred on the ego: x in [-roi_x_m / 2, roi_x_m / 2].
        roi_y_m: extent along ego y (left): y in [-roi_y_m / 2, roi_y_m / 2].
        num_points: points per element after arc-length resampling.
    """

    roi_x_m: float = 60.0
    roi_y_m: float = 30.0
    num_points: int = 20

    def __post_init__(self) -> None:
        if not (self.roi_x_m > 2 * BOUNDARY_SHRINK_M and self.roi_y_m > 2 * BOUNDARY_SHRINK_M):
            raise InvalidArgument("roi", f"region must exceed {2 * BOUNDARY_SHRINK_M} m on each side")
        if self.num_points < 2:
            raise InvalidArgument("num_points", f"need at least 2 points, got {self.num_points}")


def find_map_file(log_dir: Path) -> Path:
    """The single `map/log_map_archive_*.json` of a log directory.

    Raises:
        NotFound: no vector map in `log_dir / "map"`.
        InvalidArgument: more than one.
    """
    candidates = sorted((log_dir / "map").glob("log_map_archive_*.json"))
    if not candidates:
        raise NotFound(str(log_dir / "map"), "no log_map_archive_*.json vector map")
    if len(candidates) > 1:
        raise InvalidArgument(str(log_dir / "map"), f"{len(candidates)} vector maps, expected one")
    return candidates[0]


def load_vector_map(path: Path) -> ArgoverseStaticMap:
    """Read a vector map with av2's `ArgoverseStaticMap.from_json` (§3.4: "loaded with from_json").

    The layers the protocol needs are checked first, because av2 only logs a missing ped-crossing layer.

    Raises:
        NotFound: the file does not exist.
        InvalidArgument: the file is not JSON, lacks a layer of `REQUIRED_MAP_LAYERS`, or av2 rejects it.
    """
    if not path.is_file():
        raise NotFound(str(path), "vector map file not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidArgument(str(path), f"cannot read vector map JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise InvalidArgument(str(path), "vector map JSON must be an object")
    missing = [layer for layer in REQUIRED_MAP_LAYERS if not isinstance(data.get(layer), dict)]
    if missing:
        raise InvalidArgument(str(path), f"vector map lacks layers {missing}")
    try:
        return ArgoverseStaticMap.from_json(path)
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise InvalidArgument(str(path), f"av2 cannot parse the vector map: {exc!r}") from exc


def split_collections(geom: BaseGeometry) -> list[BaseGeometry]:
    """§3.4 helper `split_collections`: the valid, non-empty parts of a (multi-)geometry."""
    parts = list(geom.geoms) if hasattr(geom, "geoms") else [geom]
    return [g for g in parts if g.is_valid and not g.is_empty]


def _to_ego(ego_T_city: SE3, xyz_city: NDArrayF64) -> NDArrayF64:
    """§3.4 "city → ego": g2e_R = Rᵀ, g2e_t = -Rᵀt, applied as ego_T_city."""
    return ego_T_city.transform_points(np.asarray(xyz_city, dtype=np.float64))


def extract_dividers(avm: ArgoverseStaticMap, ego_T_city: SE3, patch: Polygon) -> list[LineString]:
    """§3.4 Dividers, first part: every lane segment's left and right boundary, moved to ego, clipped.

    A boundary is kept only when its mark type is not NONE or UNKNOWN; each clipped piece becomes an
    element. Duplicates (each divider is listed by both neighbouring lanes) are removed afterwards by
    `remove_repeated_lines`.
    """
    dividers: list[LineString] = []
    for lane in avm.vector_lane_segments.values():
        for polyline, mark_type in (
            (lane.right_lane_boundary, lane.right_mark_type),
            (lane.left_lane_boundary, lane.left_mark_type),
        ):
            line_local = LineString(_to_ego(ego_T_city, polyline.xyz)).intersection(patch)
            if (
                not line_local.is_empty
                and str(getattr(mark_type, "value", mark_type)) not in IGNORED_MARK_TYPES
            ):
                dividers.extend(g for g in split_collections(line_local) if isinstance(g, LineString))
    return dividers


def _overlaps(a: BaseGeometry, b: BaseGeometry) -> bool:
    """§3.4 overlap rule: buffer(0.3) intersection area > 0.2 x the shorter length."""
    length = min(a.length, b.length)
    area = float(a.buffer(OVERLAP_BUFFER_M).intersection(b.buffer(OVERLAP_BUFFER_M)).area)
    return bool(area > OVERLAP_FRACTION * length)


def remove_repeated_lines(lines: list[LineString]) -> list[LineString]:
    """§3.4 `remove_repeated_lines`: keep a line unless it overlaps one already kept (first one wins)."""
    kept: list[LineString] = []
    for line in lines:
        if not any(_overlaps(line, other) for other in kept):
            kept.append(line)
    return kept


def remove_boundary_dividers(dividers: list[LineString], boundaries: list[LineString]) -> list[LineString]:
    """§3.4 `remove_boundary_dividers`: drop dividers that overlap a boundary (same overlap rule)."""
    return [d for d in dividers if not any(_overlaps(d, b) for b in boundaries)]


def connect_lines(lines: list[LineString]) -> list[LineString]:
    """§3.4 `connect_lines`: merge lines whose endpoints are closer than 0.1 m, until none are.

    The first remaining line is extended by the first later line that touches it (reversing that line
    as needed so the join is at the touching ends); a line that touches nothing is final.
    """
    pending = list(lines)
    done: list[LineString] = []
    while pending:
        first = pending[0]
        coords1 = np.asarray(first.coords)
        merged = False
        for i in range(1, len(pending)):
            coords2 = np.asarray(pending[i].coords)
            ends1 = np.stack([coords1[0], coords1[-1]])
            ends2 = np.stack([coords2[0], coords2[-1]])
            dist = np.linalg.norm(
                ends1[:, None, :] - ends2[None, :, :], axis=-1
            )  # (2, 2): begin/end x begin/end
            if dist[0, 0] < CONNECT_EPS_M:
                joined = np.concatenate([coords2[::-1], coords1])
            elif dist[0, 1] < CONNECT_EPS_M:
                joined = np.concatenate([coords2, coords1])
            elif dist[1, 0] < CONNECT_EPS_M:
                joined = np.concatenate([coords1, coords2])
            elif dist[1, 1] < CONNECT_EPS_M:
                joined = np.concatenate([coords1, coords2[::-1]])
            else:
                continue
            pending.pop(i)
            pending[0] = LineString(joined)
            merged = True
            break
        if not merged:
            done.append(first)
            pending.pop(0)
    return done


def _merge_clip_parts(clip: BaseGeometry) -> LineString | None:
    """The line parts of a multi-part clip as one line: line-merged, concatenated if still disconnected."""
    pieces = [g for g in split_collections(clip) if g.geom_type in ("LineString", "MultiLineString")]
    if not pieces:
        return None
    merged = ops.linemerge(pieces)
    if merged.geom_type != "LineString":
        merged = LineString(np.concatenate([np.asarray(g.coords) for g in merged.geoms], axis=0))
    return merged if not merged.is_empty else None


def _closed(line: LineString) -> LineString:
    """`line` with its first point appended, unless it already ends there (within 1 mm)."""
    coords = np.asarray(line.coords)
    if np.allclose(coords[0], coords[-1], atol=1e-3):
        return line
    return LineString(np.concatenate([coords, coords[:1]], axis=0))


def get_ped_crossing_contour(polygon: Polygon, patch: Polygon) -> LineString | None:
    """§3.4 Ped crossings, `get_ped_crossing_contour`: the crossing's contour clipped to the patch.

    The exterior is made counter-clockwise and intersected with the patch. As in StreamMapNet's AV2 code:

    - a clip that is a single line is kept as it is: closed when the crossing lies inside the patch,
      open when the patch edge cuts it once and leaves one piece;
    - a clip of several parts has its point parts dropped and its line parts line-merged (concatenated
      when they stay disconnected), and is then closed (first point appended) unless it already is.

    Which case a crossing cut once falls into depends on GEOS: the clip of a ring whose start vertex lies
    inside the patch comes back in two parts, which merge into one line that is then closed.

    Returns:
        The contour, or None when the crossing lies outside the patch.
    """
    ring = polygon.exterior
    if not ring.is_ccw:
        ring = LinearRing(list(ring.coords)[::-1])
    clip = ring.intersection(patch)
    if clip.is_empty:
        return None
    if clip.geom_type == "LineString":
        return clip
    merged = _merge_clip_parts(clip)
    return _closed(merged) if merged is not None else None


def extract_ped_crossings(avm: ArgoverseStaticMap, ego_T_city: SE3, patch: Polygon) -> list[LineString]:
    """§3.4 Ped crossings (polygon_ped=True): polygon = edge1 + reversed(edge2), then its contour."""
    crossings: list[LineString] = []
    for crossing in avm.vector_pedestrian_crossings.values():
        edge1 = _to_ego(ego_T_city, crossing.edge1.xyz)
        edge2 = _to_ego(ego_T_city, crossing.edge2.xyz)
        contour = get_ped_crossing_contour(Polygon(np.concatenate([edge1, edge2[::-1]])), patch)
        if contour is not None:
            crossings.append(contour)
    return crossings


def extract_drivable_areas(avm: ArgoverseStaticMap, ego_T_city: SE3, patch: Polygon) -> list[Polygon]:
    """§3.4 Boundaries, first part: drivable-area polygons in ego, clipped to the patch, `unary_union`."""
    clipped = []
    for area in avm.vector_drivable_areas.values():
        polygon = Polygon(_to_ego(ego_T_city, area.xyz))
        if not polygon.is_valid:
            polygon = shapely.make_valid(polygon)
        clipped.append(polygon.intersection(patch))
    union = ops.unary_union(clipped)
    return [g for g in split_collections(union) if isinstance(g, Polygon)]


def _ring_pieces(ring: LinearRing, patch: Polygon) -> list[LineString]:
    lines = ring.intersection(patch)
    if isinstance(lines, MultiLineString):
        lines = ops.linemerge(lines)
    return [g for g in split_collections(lines) if isinstance(g, LineString)]


def get_drivable_area_contour(areas: list[Polygon], config: MapGTConfig) -> list[LineString]:
    """§3.4 Boundaries, `get_drivable_area_contour`: contours of the union, clipped to a shrunk patch.

    Exteriors are forced clockwise and interiors counter-clockwise (so the drivable area is on each
    boundary's right), intersected with the patch shrunk by 0.2 m on every side, and line-merged.
    """
    max_x, max_y = config.roi_x_m / 2, config.roi_y_m / 2
    shrunk = box(
        -max_x + BOUNDARY_SHRINK_M,
        -max_y + BOUNDARY_SHRINK_M,
        max_x - BOUNDARY_SHRINK_M,
        max_y - BOUNDARY_SHRINK_M,
    )
    results: list[LineString] = []
    for area in areas:
        exterior = area.exterior
        if exterior.is_ccw:
            exterior = LinearRing(list(exterior.coords)[::-1])
        results.extend(_ring_pieces(exterior, shrunk))
    for area in areas:
        for interior in area.interiors:
            ring = interior if interior.is_ccw else LinearRing(list(interior.coords)[::-1])
            results.extend(_ring_pieces(ring, shrunk))
    return results


def extract_map_geometries(
    avm: ArgoverseStaticMap, city_T_ego: SE3, config: MapGTConfig | None = None
) -> dict[str, list[LineString]]:
    """§3.4 `get_map_geom`: the clipped map elements of one ego pose, per class, as shapely lines.

    Order of the steps (as in the protocol): dividers → `remove_repeated_lines`; ped crossings;
    drivable areas → union → boundaries; `remove_boundary_dividers`; `connect_lines`.

    Args:
        avm: the log's vector map.
        city_T_ego: ego pose of the sample.
        config: region and sampling.

    Returns:
        {"ped_crossing": [...], "divider": [...], "boundary": [...]}, coordinates in the ego frame (3D).
    """
    config = config or MapGTConfig()
    ego_T_city = city_T_ego.inverse()
    patch = box(-config.roi_x_m / 2, -config.roi_y_m / 2, config.roi_x_m / 2, config.roi_y_m / 2)
    dividers = remove_repeated_lines(extract_dividers(avm, ego_T_city, patch))
    crossings = extract_ped_crossings(avm, ego_T_city, patch)
    boundaries = get_drivable_area_contour(extract_drivable_areas(avm, ego_T_city, patch), config)
    dividers = connect_lines(remove_boundary_dividers(dividers, boundaries))
    return {"ped_crossing": crossings, "divider": dividers, "boundary": boundaries}


def resample_polyline(line: LineString, num_points: int) -> NDArrayF32:
    """§3.2 points / StreamMapNet `interp_fixed_num`: `num_points` points evenly spaced by arc length.

    Uses shapely `interpolate` at `linspace(0, length, num_points)` and keeps (x, y) (`coords_dim=2`).

    Returns:
        (K, 2) float32 points.
    """
    distances = np.linspace(0.0, line.length, num_points)
    points = shapely.line_interpolate_point(line, distances)
    xy = shapely.get_coordinates(points)  # (K, 2): x, y
    out: NDArrayF32 = xy.astype(np.float32)
    return out


def vectorize(geometries: dict[str, list[LineString]], num_points: int) -> MapPolylines:
    """§3.2 vectorisation: resample every element of every class to `num_points` (x, y) points."""
    points: list[NDArrayF32] = []
    labels: list[int] = []
    for label, name in enumerate(MAP_CLASSES):
        for line in geometries.get(name, []):
            if line.length <= 0:
                continue
            points.append(resample_polyline(line, num_points))
            labels.append(label)
    stacked = np.stack(points) if points else np.zeros((0, num_points, 2), dtype=np.float32)
    return MapPolylines(points_m=stacked, labels=np.asarray(labels, dtype=np.int64))


def map_polylines(
    avm: ArgoverseStaticMap, city_T_ego: SE3, config: MapGTConfig | None = None
) -> MapPolylines:
    """The map ground truth of one ego pose: `extract_map_geometries` then `vectorize`."""
    config = config or MapGTConfig()
    return vectorize(extract_map_geometries(avm, city_T_ego, config), config.num_points)
