"""Map ground truth (StreamMapNet/MapTracker protocol) checked against independent shapely/av2 geometry."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader
from av2.geometry.se3 import SE3 as AV2SE3
from av2.map.map_api import ArgoverseStaticMap
from shapely import ops
from shapely.geometry import LinearRing, LineString, MultiLineString, Point, Polygon, box

from priormap.data.av2_reader import AV2Reader
from priormap.data.mapgt import (
    MapGTConfig,
    connect_lines,
    extract_map_geometries,
    get_ped_crossing_contour,
    map_polylines,
    remove_repeated_lines,
    resample_polyline,
)
from priormap.data.samples import MapPolylines

from .av2_fixture import FIXTURE_ROOT, FIXTURE_SPLIT, LOG_ID, annotated_timestamps

STAMPS = annotated_timestamps()
TIMESTAMPS = [STAMPS[0], STAMPS[80], STAMPS[150]]


@pytest.fixture(scope="module")
def reader() -> AV2Reader:
    return AV2Reader(FIXTURE_ROOT, FIXTURE_SPLIT)


@pytest.fixture(scope="module")
def loader() -> AV2SensorDataLoader:
    return AV2SensorDataLoader(FIXTURE_ROOT / FIXTURE_SPLIT, FIXTURE_ROOT / FIXTURE_SPLIT)


@pytest.fixture(scope="module")
def avm() -> ArgoverseStaticMap:
    path = next((FIXTURE_ROOT / FIXTURE_SPLIT / LOG_ID / "map").glob("log_map_archive_*.json"))
    return ArgoverseStaticMap.from_json(path)


def ego_SE3_city(loader: AV2SensorDataLoader, timestamp_ns: int) -> AV2SE3:
    return loader.get_city_SE3_ego(LOG_ID, timestamp_ns).inverse()


def polylines_at(reader: AV2Reader, timestamp_ns: int) -> MapPolylines:
    return map_polylines(reader.vector_map(LOG_ID), reader.city_T_ego(LOG_ID, timestamp_ns))


@pytest.mark.parametrize("timestamp_ns", TIMESTAMPS)
def test_all_classes_present_inside_region_with_20_points(reader: AV2Reader, timestamp_ns: int) -> None:
    polylines = polylines_at(reader, timestamp_ns)
    assert polylines.points_m.shape[1:] == (20, 2)
    for name in ("divider", "boundary"):
        assert len(polylines.of_class(name)) > 0, name
    xy = polylines.points_m.reshape(-1, 2)
    assert np.all(np.abs(xy[:, 0]) <= 30 + 1e-4) and np.all(np.abs(xy[:, 1]) <= 15 + 1e-4)
    boundary = polylines.of_class("boundary").reshape(-1, 2)
    assert np.all(np.abs(boundary[:, 0]) <= 29.8 + 1e-4) and np.all(np.abs(boundary[:, 1]) <= 14.8 + 1e-4)


def test_ped_crossing_cut_once_closed_only_when_its_clip_has_parts() -> None:
    # A 6 x 4 m crossing cut by the region edge x = 30. GEOS clips the ring starting at (32, 0) in
    # one piece, which StreamMapNet's AV2 code leaves open; the ring starting at (26, 0) comes back in
    # two parts, which are merged and then closed.
    patch = box(-30, -15, 30, 15)
    one_piece = get_ped_crossing_contour(Polygon([(32, 0), (32, 4), (26, 4), (26, 0)]), patch)
    two_parts = get_ped_crossing_contour(Polygon([(26, 0), (32, 0), (32, 4), (26, 4)]), patch)
    assert one_piece is not None and two_parts is not None
    assert list(one_piece.coords) == [(30, 4), (26, 4), (26, 0), (30, 0)]
    assert list(two_parts.coords) == [(30, 4), (26, 4), (26, 0), (30, 0), (30, 4)]
    inside = get_ped_crossing_contour(Polygon([(0, 0), (6, 0), (6, 4), (0, 4)]), patch)
    assert inside is not None and inside.is_closed
    assert get_ped_crossing_contour(Polygon([(40, 0), (46, 0), (46, 4), (40, 4)]), patch) is None


def test_ped_crossings_closed_as_streammapnet_closes_them(
    reader: AV2Reader, loader: AV2SensorDataLoader, avm: ArgoverseStaticMap
) -> None:
    # Independently of `mapgt`: each crossing's counter-clockwise ring clipped with av2's transform; a
    # contour is closed exactly when the crossing lies inside or its clip has several parts.
    region = box(-30, -15, 30, 15)
    closed_as_expected, cut_open = [], 0
    for timestamp_ns in STAMPS[::10]:
        transform = ego_SE3_city(loader, timestamp_ns)
        clips = []
        for pc in avm.get_scenario_ped_crossings():
            e1 = transform.transform_point_cloud(pc.edge1.xyz)[:, :2]
            e2 = transform.transform_point_cloud(pc.edge2.xyz)[:, :2]
            ring = Polygon(np.concatenate([e1, e2[::-1]])).exterior
            ring = ring if ring.is_ccw else LinearRing(list(ring.coords)[::-1])
            if not (clip := ring.intersection(region)).is_empty:
                clips.append(clip)
        ours = polylines_at(reader, timestamp_ns).of_class("ped_crossing")
        assert len(ours) == len(clips)
        for crossing, clip in zip(ours, clips, strict=True):
            expect_closed = clip.geom_type != "LineString" or clip.is_closed
            cut_open += not expect_closed
            closed_as_expected.append(np.allclose(crossing[0], crossing[-1], atol=1e-3) == expect_closed)
    assert cut_open > 10  # the rule matters on this log
    assert all(closed_as_expected)


@pytest.mark.parametrize("timestamp_ns", TIMESTAMPS)
def test_dividers_lie_on_marked_lane_boundaries(
    reader: AV2Reader, loader: AV2SensorDataLoader, avm: ArgoverseStaticMap, timestamp_ns: int
) -> None:
    transform = ego_SE3_city(loader, timestamp_ns)
    marked, unmarked = [], []
    for lane in avm.get_scenario_lane_segments():
        for bound, mark in (
            (lane.left_lane_boundary, lane.left_mark_type),
            (lane.right_lane_boundary, lane.right_mark_type),
        ):
            line = LineString(transform.transform_point_cloud(bound.xyz)[:, :2])
            (unmarked if mark.value in ("NONE", "UNKNOWN") else marked).append(line)
    marked_union = ops.unary_union(marked)
    region = box(-30, -15, 30, 15)
    dividers = polylines_at(reader, timestamp_ns).of_class("divider")
    for divider in dividers:
        # Resampled points lie on the marked boundaries (up to float32 rounding), never on unmarked only.
        assert max(marked_union.distance(Point(p)) for p in divider) < 1e-3
    # Coverage: most of the marked boundary length inside the region is represented by a divider or by
    # a boundary (the protocol drops dividers that duplicate a boundary).
    outputs = ops.unary_union([LineString(d) for d in polylines_at(reader, timestamp_ns).points_m])
    clipped = marked_union.intersection(region)
    samples = [clipped.interpolate(d) for d in np.arange(0.0, clipped.length, 1.0)]
    assert samples
    covered = np.mean([outputs.distance(p) < 0.5 for p in samples])
    assert covered > 0.85


@pytest.mark.parametrize("timestamp_ns", TIMESTAMPS)
def test_boundaries_trace_drivable_union_with_area_on_the_right(
    reader: AV2Reader, loader: AV2SensorDataLoader, avm: ArgoverseStaticMap, timestamp_ns: int
) -> None:
    transform = ego_SE3_city(loader, timestamp_ns)
    union = ops.unary_union(
        [
            Polygon(transform.transform_point_cloud(a.xyz)[:, :2])
            for a in avm.get_scenario_vector_drivable_areas()
        ]
    )
    edges = union.boundary
    right_inside = []
    for boundary in polylines_at(reader, timestamp_ns).of_class("boundary"):
        assert max(edges.distance(Point(p)) for p in boundary) < 0.05
        for a, b in itertools.pairwise(boundary):
            step = b - a
            if np.linalg.norm(step) < 0.5:
                continue
            normal_right = np.array([step[1], -step[0]]) / np.linalg.norm(step)
            mid = (a + b) / 2
            right_inside.append(union.contains(Point(mid + 0.3 * normal_right)))
            right_inside.append(not union.contains(Point(mid - 0.3 * normal_right)))
    assert len(right_inside) > 20
    assert np.mean(right_inside) > 0.9


@pytest.mark.parametrize("timestamp_ns", TIMESTAMPS)
def test_ped_crossings_match_independent_clip(
    reader: AV2Reader, loader: AV2SensorDataLoader, avm: ArgoverseStaticMap, timestamp_ns: int
) -> None:
    transform = ego_SE3_city(loader, timestamp_ns)
    region = box(-30, -15, 30, 15)
    clipped = []
    for pc in avm.get_scenario_ped_crossings():
        e1 = transform.transform_point_cloud(pc.edge1.xyz)[:, :2]
        e2 = transform.transform_point_cloud(pc.edge2.xyz)[:, :2]
        ring_in_region = Polygon(np.concatenate([e1, e2[::-1]])).exterior.intersection(region)
        if not ring_in_region.is_empty:
            clipped.append(Polygon(np.concatenate([e1, e2[::-1]])))
    ours = polylines_at(reader, timestamp_ns).of_class("ped_crossing")
    assert len(ours) == len(clipped)
    areas = ops.unary_union([p.intersection(region) for p in clipped])
    edges = ops.unary_union([p.exterior for p in clipped])
    for crossing in ours:
        # Inside the clipped crossing; mostly on its outline (the rest is the closing chord).
        assert max(areas.distance(Point(p)) for p in crossing) < 1e-3
        assert np.mean([edges.distance(Point(p)) < 1e-3 for p in crossing]) > 0.5


def test_resample_even_arc_length() -> None:
    line = LineString([(0, 0), (10, 0), (10, 9)])
    points = resample_polyline(line, 20)
    assert points.shape == (20, 2)
    np.testing.assert_allclose(points[0], [0, 0])
    np.testing.assert_allclose(points[-1], [10, 9], atol=1e-6)
    arc = np.array([line.project(Point(p)) for p in points])
    np.testing.assert_allclose(np.diff(arc), line.length / 19, atol=1e-5)


def test_remove_repeated_and_connect_lines() -> None:
    a = LineString([(0, 0), (10, 0)])
    a_twin = LineString([(10, 0.05), (0, 0.05)])  # the same divider listed by the neighbouring lane
    other = LineString([(0, 5), (10, 5)])
    assert remove_repeated_lines([a, a_twin, other]) == [a, other]
    b = LineString([(10.05, 0), (20, 0)])
    c = LineString([(30, 0), (20.05, 0)])  # reversed, touches b's end
    merged = connect_lines([a, b, c, other])
    assert len(merged) == 2
    np.testing.assert_allclose(merged[0].length, 30.0, atol=1e-6)  # gaps < 0.1 m are bridged
    np.testing.assert_allclose(np.asarray(merged[0].coords)[[0, -1]], [[0, 0], [30, 0]])
    assert isinstance(ops.linemerge(MultiLineString(merged)), MultiLineString)


def test_region_config_changes_extent(reader: AV2Reader) -> None:
    t = TIMESTAMPS[1]
    big = map_polylines(reader.vector_map(LOG_ID), reader.city_T_ego(LOG_ID, t), MapGTConfig(100, 50, 10))
    assert big.points_m.shape[1] == 10
    assert np.abs(big.points_m[..., 0]).max() > 30
    geoms = extract_map_geometries(reader.vector_map(LOG_ID), reader.city_T_ego(LOG_ID, t))
    assert set(geoms) == {"ped_crossing", "divider", "boundary"}
