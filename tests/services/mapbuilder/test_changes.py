"""Change detection on a scene whose geometry is known exactly: a street seen by a forward camera.

The prior and the new drive differ by one thing per test: a box that left, a box that came, paint
that went. Depth maps are ray-cast analytically (ground plane and boxes), so each test isolates the
detector's logic from reconstruction noise.
"""

from __future__ import annotations

import dataclasses
import json
import time
import urllib.request

import numpy as np
import pytest

from priormap.changes import KIND_ADDED, KIND_APPEARANCE, KIND_REMOVED, ContradictionIndex, cells_of
from priormap.errors import InvalidArgument
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.mapformat import LayerPoints, TileKey, TraversalMeta
from priormap.retrieval import PatchQuery
from priormap_client.maptile import MapTileClient
from priormap_mapbuilder.builder import LayerWriter, fetch_prior
from priormap_mapbuilder.changes import ChangeConfig, PriorPoints, ViewDepth, detect_changes, view_depth
from priormap_mapbuilder.pipeline import BuiltTraversal, StageCounts
from priormap_maptile.synthetic import synthetic_revisit, synthetic_scene
from tests.support.procs import MapTileProcess, maptile_process

CITY = "SYN"
GREY, WHITE = 90, 230
BOX = (10.0, 12.0, 1.0, 3.0, 1.5)  # x0, x1, y0, y1, height: a parked van's size, right of the road
WALL = (26.0, 26.4, -6.0, 8.0, 6.0)  # a facade behind, in every scene: rays past the van end on it
K = PinholeIntrinsics(fx_px=120.0, fy_px=120.0, cx_px=96.0, cy_px=72.0, width_px=192, height_px=144)


def _camera(x_m: float, y_m: float = 2.0, pitch_rad: float = 0.15) -> SE3:
    """city_T_cam of a camera at 1.6 m looking along +x, pitched down (OpenCV axes)."""
    c, s = np.cos(pitch_rad), np.sin(pitch_rad)
    forward = np.array([c, 0.0, -s])
    right = np.array([0.0, -1.0, 0.0])
    down = np.cross(forward, right)
    return SE3(np.stack([right, down, forward], axis=1), np.array([x_m, y_m, 1.6]))


def _raycast(city_T_cam: SE3, boxes: list[tuple[float, float, float, float, float]]) -> np.ndarray:
    """(H, W) camera-z depth of the ground plane z = 0 and axis-aligned boxes standing on it."""
    u, v = np.meshgrid(np.arange(K.width_px) + 0.5, np.arange(K.height_px) + 0.5)
    rays_cam = np.stack([(u - K.cx_px) / K.fx_px, (v - K.cy_px) / K.fy_px, np.ones_like(u)], axis=-1)
    dirs = rays_cam @ np.asarray(city_T_cam.rotation).T  # city frame, camera-z = 1 per ray
    origin = np.asarray(city_T_cam.translation)
    t = np.where(dirs[..., 2] < -1e-9, -origin[2] / np.minimum(dirs[..., 2], -1e-9), np.inf)
    for x0, x1, y0, y1, h in boxes:
        lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, h])
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (lo - origin) / dirs, (hi - origin) / dirs
        near = np.nanmax(np.minimum(a, b), axis=-1)
        far = np.nanmin(np.maximum(a, b), axis=-1)
        t = np.where((near <= far) & (near > 0), np.minimum(t, near), t)
    return np.where(t <= 60.0, t, np.inf)


def _views(boxes: list[tuple[float, float, float, float, float]]) -> list[ViewDepth]:
    out = []
    for x in (0.0, 1.0, 2.0, 3.0):
        pose = _camera(x)
        z = _raycast(pose, [WALL, *boxes])
        out.append(view_depth(pose, K, z, np.isfinite(z), width_px=96))
    return out


def _ground(
    paint: bool, hole: tuple[float, float, float, float, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Ground points every 0.2 m over x 4..24, y -4..6; a 0.2 m wide lane line at y = 0 when `paint`."""
    x, y = np.meshgrid(np.arange(4.0, 24.0, 0.2) + 0.1, np.arange(-4.0, 6.0, 0.2) + 0.1, indexing="ij")
    xyz = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    if hole is not None:
        x0, x1, y0, y1, _ = hole
        xyz = xyz[~((xyz[:, 0] > x0) & (xyz[:, 0] < x1) & (xyz[:, 1] > y0) & (xyz[:, 1] < y1))]
    rgb = np.full((len(xyz), 3), GREY, np.uint8)
    if paint:
        rgb[np.abs(xyz[:, 1] - 0.1) < 0.15] = WHITE
    return xyz, rgb


def _box_surface(box: tuple[float, float, float, float, float]) -> np.ndarray:
    """Points every 0.2 m on a box's four sides and top."""
    x0, x1, y0, y1, h = box
    xs, ys, zs = np.arange(x0, x1 + 1e-6, 0.2), np.arange(y0, y1 + 1e-6, 0.2), np.arange(0.1, h, 0.2)
    sides = [np.array([[x, y, z] for x in xs for z in zs for y in (y0, y1)])]
    sides.append(np.array([[x, y, z] for y in ys for z in zs for x in (x0, x1)]))
    sides.append(np.array([[x, y, h] for x in xs for y in ys]))
    return np.concatenate(sides)


def _layer(xyz: np.ndarray, rgb: np.ndarray) -> LayerPoints:
    n = len(xyz)
    return LayerPoints(
        xyz.astype(np.float32), np.ones(n, np.float16), rgb.astype(np.uint8), np.zeros((n, 64), np.float16)
    )


def _meta() -> TraversalMeta:
    return TraversalMeta("new-drive", "new-drive", CITY, start_time_ns=2_000, end_time_ns=3_000)


def _scene(with_box: bool, paint: bool) -> tuple[np.ndarray, np.ndarray]:
    xyz, rgb = _ground(paint, hole=BOX if with_box else None)
    wall = _box_surface(WALL)
    xyz = np.concatenate([xyz, wall])
    rgb = np.concatenate([rgb, np.full((len(wall), 3), 120, np.uint8)])
    if with_box:
        surface = _box_surface(BOX)
        xyz = np.concatenate([xyz, surface])
        rgb = np.concatenate([rgb, np.full((len(surface), 3), 150, np.uint8)])
    return xyz, rgb


def _cells_xy(ids_cells: np.ndarray) -> set[tuple[int, int]]:
    return {(int(a), int(b)) for a, b in ids_cells}


def _box_cells() -> set[tuple[int, int]]:
    x0, x1, y0, y1, _ = BOX
    return {(i, j) for i in range(int(x0 / 0.5), int(x1 / 0.5)) for j in range(int(y0 / 0.5), int(y1 / 0.5))}


def _tiles(xyz: np.ndarray, rgb: np.ndarray) -> dict[TileKey, LayerPoints]:
    keys = np.floor(xyz[:, :2] / 50.0).astype(int)
    return {
        TileKey(CITY, int(tx), int(ty)): _layer(
            xyz[(keys[:, 0] == tx) & (keys[:, 1] == ty)], rgb[(keys[:, 0] == tx) & (keys[:, 1] == ty)]
        )
        for tx, ty in {tuple(k) for k in keys}
    }


def _changes(prior_box: bool, new_box: bool, prior_paint: bool = True, new_paint: bool = True):
    prior_xyz, prior_rgb = _scene(prior_box, prior_paint)
    new_xyz, new_rgb = _scene(new_box, new_paint)
    views = _views([BOX] if new_box else [])
    return detect_changes(_meta(), PriorPoints(prior_xyz, prior_rgb), _tiles(new_xyz, new_rgb), views)


def _found(doc, kind: int) -> set[tuple[int, int]]:
    return (
        set().union(*(_cells_xy(c.cells[(c.kinds & kind) != 0]) for c in doc.tiles)) if doc.tiles else set()
    )


def test_an_unchanged_scene_has_no_change() -> None:
    doc = _changes(prior_box=True, new_box=True)
    assert doc.tiles == ()


def test_a_box_that_left_is_removed_where_it_stood() -> None:
    doc = _changes(prior_box=True, new_box=False)
    removed = _found(doc, KIND_REMOVED)
    box = _box_cells()
    assert len(removed & box) >= 0.5 * len(box)
    assert removed <= {(i + di, j + dj) for i, j in box for di in (-1, 0, 1) for dj in (-1, 0, 1)}
    assert _found(doc, KIND_ADDED) == set() and _found(doc, KIND_APPEARANCE) == set()
    voxels = np.concatenate([c.contradicted_voxels for c in doc.tiles])
    assert len(voxels) and np.all((voxels[:, 2] >= 0) & (voxels[:, 2] * 0.2 <= BOX[4] + 0.2))


def test_a_box_that_came_is_added_where_it_stands() -> None:
    """Found where the van hides ground the prior saw (its front and sides; its top hides the wall)."""
    doc = _changes(prior_box=False, new_box=True)
    added = _found(doc, KIND_ADDED)
    box = _box_cells()
    assert len(added & box) >= 0.25 * len(box)
    assert added <= {(i + di, j + dj) for i, j in box for di in (-1, 0, 1) for dj in (-1, 0, 1)}
    assert _found(doc, KIND_REMOVED) == set()


def test_removed_paint_is_an_appearance_change_along_the_line() -> None:
    doc = _changes(prior_box=False, new_box=False, prior_paint=True, new_paint=False)
    changed = _found(doc, KIND_APPEARANCE)
    assert len(changed) >= 20
    assert {j for _, j in changed} <= {-1, 0}  # the 0.5 m cells that hold the line at y = 0 .. 0.2
    assert _found(doc, KIND_REMOVED) == set() and _found(doc, KIND_ADDED) == set()


def test_brightness_is_relative_to_the_drive_so_lighting_is_no_change() -> None:
    prior_xyz, prior_rgb = _scene(False, True)
    darker = (prior_rgb.astype(np.float64) * 0.6).astype(np.uint8)
    doc = detect_changes(_meta(), PriorPoints(prior_xyz, prior_rgb), _tiles(prior_xyz, darker), _views([]))
    assert doc.tiles == ()


def test_each_prior_drive_is_judged_against_its_own_lighting() -> None:
    """Two dim drives and a bright one make the prior: the bright one's asphalt is no paint that went."""
    xyz, rgb = _scene(False, True)
    dim = (rgb.astype(np.float64) * 0.4).astype(np.uint8)
    layers = [{"xyz_city": xyz, "rgb": dim}] * 2 + [{"xyz_city": xyz, "rgb": rgb}]
    prior = PriorPoints.from_layers(layers, sources=["dim-1", "dim-2", "bright"])
    assert detect_changes(_meta(), prior, _tiles(xyz, rgb), _views([])).tiles == ()
    pooled = PriorPoints(prior.xyz_city, prior.rgb)  # one median over both: the bright asphalt stands out
    assert _found(detect_changes(_meta(), pooled, _tiles(xyz, rgb), _views([])), KIND_APPEARANCE)


def test_a_canopy_that_looks_different_is_no_repaint() -> None:
    """Cells whose lowest point is a tree crown above the cameras are not painted ground."""
    crown = (12.0, 15.0, -3.0, -1.0, 3.5)  # x0, x1, y0, y1, top; nothing seen below it
    x0, x1, y0, y1, top = crown
    xs, ys = np.meshgrid(np.arange(x0, x1, 0.2) + 0.1, np.arange(y0, y1, 0.2) + 0.1, indexing="ij")
    canopy = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, top)], axis=1)
    ground, grey = _ground(paint=True, hole=(*crown[:4], 0.0))
    xyz = np.concatenate([ground, canopy])
    shaded = np.concatenate([grey, np.full((len(canopy), 3), GREY, np.uint8)])
    sunlit = np.concatenate([grey, np.full((len(canopy), 3), WHITE, np.uint8)])
    views = _views([(*crown[:4], top)])  # seen from below, the crown is a block
    doc = detect_changes(_meta(), PriorPoints(xyz, shaded), _tiles(xyz, sunlit), views)
    assert doc.tiles == ()
    low = dataclasses.replace(ChangeConfig(), min_camera_height_m=-10.0)  # the rule off: it is found
    doc = detect_changes(_meta(), PriorPoints(xyz, shaded), _tiles(xyz, sunlit), views, low)
    assert _found(doc, KIND_APPEARANCE)


def test_a_facade_first_seen_in_front_of_a_roof_is_no_new_building() -> None:
    """The prior saw a building's roof from afar, never its front: seeing the front is new coverage.

    The roof lies behind the facade in the new views, but it is no ground the prior saw through.
    """
    house = (16.0, 20.0, 3.0, 6.0, 8.0)
    x0, x1, y0, y1, h = house
    ground, _ = _ground(paint=False, hole=house)
    rx, ry = np.meshgrid(np.arange(x0, x1, 0.2) + 0.1, np.arange(y0, y1, 0.2) + 0.1, indexing="ij")
    roof = np.stack([rx.ravel(), ry.ravel(), np.full(rx.size, h)], axis=1)
    fy, fz = np.meshgrid(np.arange(y0, y1, 0.2) + 0.1, np.arange(0.0, h, 0.2) + 0.1, indexing="ij")
    front = np.stack([np.full(fy.size, x0), fy.ravel(), fz.ravel()], axis=1)
    prior = PriorPoints(np.concatenate([ground, roof]), np.full((len(ground) + len(roof), 3), GREY, np.uint8))
    new_xyz = np.concatenate([ground, roof, front, _box_surface(BOX)])  # and a van that came
    new = _tiles(new_xyz, np.full((len(new_xyz), 3), GREY, np.uint8))
    added = _found(detect_changes(_meta(), prior, new, _views([house, BOX])), KIND_ADDED)
    assert len(added & _box_cells()) >= 0.25 * len(_box_cells())  # the van is found
    assert not {(i, j) for i, j in added if i >= 2 * x0}  # the facade is not


def test_stereo_noise_its_own_drive_sees_through_is_no_new_object() -> None:
    """Points floating over the road in the new layers, where the new drive's own views see the road.

    A depth error of one view lands in free space the prior saw through, as a new object would; the
    drive's other views see through it, so it is noise. The same points in the views' depths are found.
    """
    blob = (14.0, 16.0, -2.0, -0.5, 1.2)  # x0, x1, y0, y1, top; a van-sized cloud over the lane
    x0, x1, y0, y1, top = blob
    gx, gy, gz = np.meshgrid(np.arange(x0, x1, 0.2), np.arange(y0, y1, 0.2), np.arange(0.6, top, 0.2))
    cloud = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1) + 0.05
    prior_xyz, prior_rgb = _scene(False, True)
    new_xyz = np.concatenate([prior_xyz, cloud])
    new = _tiles(new_xyz, np.concatenate([prior_rgb, np.full((len(cloud), 3), GREY, np.uint8)]))
    noise = detect_changes(_meta(), PriorPoints(prior_xyz, prior_rgb), new, _views([]))
    assert _found(noise, KIND_ADDED) == set()
    unchecked = dataclasses.replace(ChangeConfig(), max_self_through_share=1.0)  # the self-check off
    doc = detect_changes(_meta(), PriorPoints(prior_xyz, prior_rgb), new, _views([]), unchecked)
    assert len(_found(doc, KIND_ADDED)) >= 4
    solid = detect_changes(_meta(), PriorPoints(prior_xyz, prior_rgb), new, _views([(x0, x1, y0, y1, top)]))
    assert len(_found(solid, KIND_ADDED)) >= 4  # seen by its drive's views, it stands


def test_a_removal_counts_where_several_drives_saw_the_surface() -> None:
    """A van one earlier drive alone put there is its stereo error; seen by two, or merged, it went."""
    prior_xyz, prior_rgb = _scene(with_box=True, paint=True)
    new_xyz, new_rgb = _scene(with_box=False, paint=True)
    new, views = _tiles(new_xyz, new_rgb), _views([])
    ones = np.ones(len(prior_xyz), np.int64)

    def removed(layers: list[dict[str, np.ndarray]], sources: list[str]) -> set[tuple[int, int]]:
        return _found(
            detect_changes(_meta(), PriorPoints.from_layers(layers, sources), new, views), KIND_REMOVED
        )

    layer = {"xyz_city": prior_xyz, "rgb": prior_rgb, "traversal_count": ones}
    assert removed([layer], ["one"]) == set()
    assert len(removed([layer, layer], ["one", "two"]) & _box_cells()) >= 0.5 * len(_box_cells())
    merged = {**layer, "traversal_count": 3 * ones}  # one compacted layer that stands for three drives
    assert len(removed([merged], ["merged"]) & _box_cells()) >= 0.5 * len(_box_cells())
    support = PriorPoints.from_layers([merged, layer], ["merged", "one"]).voxel_support()
    assert support is not None and set(support.tolist()) == {4}


def test_voxel_support_sums_each_sources_largest_count_per_voxel() -> None:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0.0, 2.0, (3000, 3))  # 1000 voxels of 0.2 m, three points each on average
    source, counts = rng.integers(0, 3, len(xyz)), rng.integers(1, 5, len(xyz))
    support = PriorPoints(xyz, np.zeros((len(xyz), 3), np.uint8), source, counts).voxel_support()
    voxel = [tuple(v) for v in np.floor(xyz / 0.2).astype(int).tolist()]
    best: dict[tuple[tuple[int, ...], int], int] = {}
    for v, s, c in zip(voxel, source.tolist(), counts.tolist(), strict=True):
        best[(v, s)] = max(best.get((v, s), 0), c)
    total: dict[tuple[int, ...], int] = {}
    for (v, _), c in best.items():
        total[v] = total.get(v, 0) + c
    assert support is not None and support.tolist() == [total[v] for v in voxel]
    assert PriorPoints(xyz, np.zeros((len(xyz), 3), np.uint8)).voxel_support() is None


def test_prior_sources_must_name_every_layer() -> None:
    xyz, rgb = _scene(False, True)
    with pytest.raises(InvalidArgument, match="sources"):
        PriorPoints.from_layers([{"xyz_city": xyz, "rgb": rgb}] * 2, sources=["only-one"])


def test_contradicted_points_of_older_layers_are_dropped_and_newer_ones_kept() -> None:
    doc = _changes(prior_box=True, new_box=False)
    index = ContradictionIndex([doc])
    surface = _box_surface(BOX).astype(np.float32)
    tile = TileKey(CITY, 0, 0)
    older = index.dropped(tile, surface, layer_start_ns=1_000)
    assert older is not None and older.mean() > 0.5
    assert index.dropped(tile, surface, layer_start_ns=5_000) is None  # a later drive saw it again
    ground, _ = _ground(paint=False)
    dropped = index.dropped(tile, ground[cells_of(ground)[:, 1] >= 0].astype(np.float32), 1_000)
    assert dropped is None or dropped.mean() < 0.01


def test_old_paint_is_dropped_where_a_newer_drive_saw_it_gone() -> None:
    """A removed line: the older layer's paint along it is contradicted, asphalt off the line is not."""
    doc = _changes(prior_box=False, new_box=False, prior_paint=True, new_paint=False)
    index = ContradictionIndex([doc])
    ground, rgb = _ground(paint=True)
    in_tile = ground[:, 1] >= 0  # tile (0, 0); the line's lower half lies in tile (0, -1)
    ground, rgb = ground[in_tile].astype(np.float32), rgb[in_tile]
    dropped = index.dropped(TileKey(CITY, 0, 0), ground, layer_start_ns=1_000)
    assert dropped is not None
    paint = rgb[:, 0] == WHITE
    near = (ground[:, 0] > 6.0) & (ground[:, 0] < 16.0)  # within the cameras' appearance range
    assert dropped[paint & near].mean() > 0.8
    assert not dropped[np.abs(ground[:, 1] - 0.1) > 1.0].any()  # a metre off the line nothing goes
    assert index.dropped(TileKey(CITY, 0, 0), ground, layer_start_ns=5_000) is None


def test_bad_thresholds_are_refused() -> None:
    with pytest.raises(InvalidArgument):
        ChangeConfig(removed_share=0.0)
    with pytest.raises(InvalidArgument):
        ChangeConfig(min_through_views=0)
    with pytest.raises(InvalidArgument):
        ChangeConfig(max_self_through_share=1.5)


def test_the_writer_detects_against_the_served_prior_and_commits_the_changes(maptile: MapTileProcess) -> None:
    """Builder -> a real map-tile process: prior read over gRPC, changes committed with the layers."""
    prior_xyz, prior_rgb = _scene(with_box=True, paint=True)
    with MapTileClient(maptile.grpc_target) as client:
        for i in (1, 2):  # two drives saw the van: its leaving counts
            old = TraversalMeta(f"old-{i}", f"old-{i}", CITY, start_time_ns=1_000 + i, end_time_ns=1_500)
            client.ingest_traversal(old, _tiles(prior_xyz, prior_rgb))
    new_xyz, new_rgb = _scene(with_box=False, paint=True)
    built = BuiltTraversal(_meta(), _tiles(new_xyz, new_rgb), StageCounts(), tuple(_views([])))
    written = LayerWriter(maptile.grpc_target).write(built)
    assert written["changes"]["area_m2"]["removed"] >= 2.0
    assert set(written["seconds"]) == {"prior", "compare", "judge", "commit"}  # where an ingest's time goes
    assert all(s >= 0 for s in written["seconds"].values()) and written["seconds"]["compare"] > 0
    assert written["prior_points"] == 2 * len(prior_xyz)  # what it compared against
    with urllib.request.urlopen(f"{maptile.http_base}/v1/changes?city={CITY}", timeout=30) as response:
        items = json.load(response)
    assert {(i["traversal_id"], i["tx"], i["ty"]) for i in items} == {("new-drive", 0, 0)}
    assert "removed" in items[0]["kinds"] and items[0]["contradicted_voxels"] > 0
    query = PatchQuery(CITY, SE3.from_yaw(0.0, np.array([11.0, 2.0, 0.0])), range_m=3.0)
    with MapTileClient(maptile.grpc_target) as client:
        served = client.get_patch(query)
        kept = client.get_patch(dataclasses.replace(query, keep_contradicted=True))
    high = lambda p: int(np.count_nonzero(p.columns["xyz_ego"][:, 2] > 0.5))  # noqa: E731
    assert high(kept) > 100 and high(served) < 0.2 * high(kept)  # the van left the prior


def test_the_prior_of_a_compacted_tile_is_its_merged_voxels(tmp_path) -> None:
    """Change detection reads what a vehicle reads: a compacted tile's voxels, not every drive's points."""
    tiles = [TileKey(CITY, 0, 0), TileKey(CITY, 1, 0)]
    scenes = {t: synthetic_scene(t, 3000, 64) for t in tiles}
    drives = [synthetic_revisit(i, scenes, city=CITY) for i in range(3)]
    env = {"PRIORMAP_MAPTILE_COMPACT_INTERVAL_S": "0.3", "PRIORMAP_MAPTILE_COMPACT_MIN_NEW_LAYERS": "1"}
    with (
        maptile_process(tmp_path / "map.zarr", tmp_path / "logs", zenoh=False, env=env) as mp,
        MapTileClient(mp.grpc_target) as client,
    ):
        for meta, layers in drives:
            client.ingest_traversal(meta, layers)
        deadline = time.monotonic() + 30
        while any(
            len(t.covered) < 3
            for t in client.get_tiles(CITY, SE3.identity(), 100.0, {}, merged=True)[0].tiles
        ):
            assert time.monotonic() < deadline, mp.log()
            time.sleep(0.2)
        new = TraversalMeta("new-drive", "new-drive", CITY, start_time_ns=10**19, end_time_ns=10**19 + 1)
        merged = fetch_prior(client, new, tiles)
        again = fetch_prior(client, drives[0][0], tiles)  # a re-ingest: its own old points stay out
    every = sum(p.point_count for _, layers in drives for p in layers.values())
    others = sum(p.point_count for _, layers in drives[1:] for p in layers.values())
    assert len(merged.xyz_city) <= 2 * 3000 < every  # one point per voxel of the scene
    assert len(again.xyz_city) == others
    # brightness is judged per drive: a merged tile is one source, the two other drives one each
    assert merged.source is not None and len(np.unique(merged.source)) == len(tiles)
    assert again.source is not None and len(np.unique(again.source)) == 2
