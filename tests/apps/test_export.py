"""`priormap export` against a real map-tile process, its files read back by pypcd4 and plyfile."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from plyfile import PlyData
from pypcd4 import PointCloud

from priormap.geometry import SE3
from priormap_client import MapTileClient
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.cli import run_priormap
from tests.support.procs import maptile_process

CITY = "PIT"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    with maptile_process(
        root / "map.zarr", root, zenoh=False, env={"PRIORMAP_MAPTILE_READ_TOKEN": "reader"}
    ) as mp:
        with MapTileClient(mp.grpc_target, token="reader") as client:
            for i in range(2):
                meta, layers = synthetic_traversal(i, city=CITY, points_per_tile=400)
                client.ingest_traversal(meta, layers)
        yield mp


@pytest.fixture(scope="module")
def stored(server):
    """Every stored point of the city (xyz in the city frame, rgb), from the differential fetch."""
    with MapTileClient(server.grpc_target, token="reader") as client:
        _, layers = client.get_tiles(CITY, SE3.identity(), 100.0, {}, ("xyz_city", "rgb"))
    xyz = np.concatenate([cols["xyz_city"] for cols in layers.values()]).astype(np.float64)
    rgb = np.concatenate([cols["rgb"] for cols in layers.values()])
    return xyz, rgb


def _export(server, out, *args: str) -> dict:
    done = run_priormap("export", "--maptile", server.grpc_target, "--token", "reader", "--city", CITY,
                "--out", str(out), "--json", *args)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def _sorted(xyz: np.ndarray) -> np.ndarray:
    return xyz[np.lexsort(xyz.T[::-1])]


def test_pcd_cells_hold_every_point_once_and_match_their_metadata(server, stored, tmp_path):
    summary = _export(server, tmp_path, "--format", "pcd", "--voxel", "0", "--cell", "25")
    metadata = yaml.safe_load((tmp_path / "pointcloud_map_metadata.yaml").read_text())
    assert metadata.pop("x_resolution") == 25 and metadata.pop("y_resolution") == 25
    assert len(metadata) == 9 * 4  # the synthetic map's 3 x 3 tiles, each cut into 2 x 2 cells
    parts = []
    for name, (x0, y0) in metadata.items():
        cloud = PointCloud.from_path(tmp_path / name)
        assert cloud.fields == ("x", "y", "z", "rgb", "confidence")
        xyz = cloud.numpy(("x", "y", "z")).astype(np.float64)
        assert (xyz[:, 0] >= x0).all() and (xyz[:, 0] < x0 + 25).all()
        assert (xyz[:, 1] >= y0).all() and (xyz[:, 1] < y0 + 25).all()
        parts.append(xyz)
    exported = np.concatenate(parts)
    assert summary["points"] == len(exported) == len(stored[0])
    np.testing.assert_allclose(_sorted(exported), _sorted(stored[0]), atol=1e-4)


def test_pcd_colours_are_pcl_packed(server, stored, tmp_path):
    _export(server, tmp_path, "--format", "pcd", "--voxel", "0", "--tile", "0,0")
    (name,) = [n for n in yaml.safe_load((tmp_path / "pointcloud_map_metadata.yaml").read_text())
               if n.endswith(".pcd")]  # fmt: skip
    cloud = PointCloud.from_path(tmp_path / name)
    packed = cloud.numpy(("rgb",))[:, 0].astype(np.float32).view(np.uint32)
    rgb = np.column_stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255]).astype(np.uint8)
    xyz = cloud.numpy(("x", "y", "z")).astype(np.float64)
    in_tile = (stored[0][:, :2] >= 0).all(axis=1) & (stored[0][:, :2] < 50).all(axis=1)
    want = stored[1][in_tile][np.lexsort(stored[0][in_tile].T[::-1])]
    np.testing.assert_array_equal(rgb[np.lexsort(xyz.T[::-1])], want)


def test_ply_of_a_region_keeps_only_its_points(server, stored, tmp_path):
    region = (-10.0, -20.0, 30.0, 15.0)
    summary = _export(server, tmp_path, "--format", "ply", "--voxel", "0", "--region", *map(str, region))
    vertex = PlyData.read(tmp_path / f"{CITY}.ply")["vertex"]
    xyz = np.column_stack([vertex["x"], vertex["y"], vertex["z"]])
    x, y = stored[0][:, 0], stored[0][:, 1]
    inside = (x >= region[0]) & (x < region[2]) & (y >= region[1]) & (y < region[3])
    assert summary["points"] == len(xyz) == int(inside.sum()) > 0
    np.testing.assert_allclose(_sorted(xyz), _sorted(stored[0][inside]), atol=1e-4)


def test_voxel_export_keeps_one_point_per_voxel(server, stored, tmp_path):
    summary = _export(server, tmp_path, "--format", "ply", "--voxel", "1.0", "--tile", "0,0")
    vertex = PlyData.read(tmp_path / f"{CITY}.ply")["vertex"]
    voxels = np.floor(np.column_stack([vertex["x"], vertex["y"], vertex["z"]]) / 1.0).astype(np.int64)
    in_tile = (stored[0][:, :2] >= 0).all(axis=1) & (stored[0][:, :2] < 50).all(axis=1)
    assert len(np.unique(voxels, axis=0)) == summary["points"] < int(in_tile.sum())


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--cell", "30"), "does not divide"),
        (("--region", "5", "0", "1", "10"), "maximum must exceed"),
        (("--tile", "40,40"), "no stored tile"),
        (("--tile", "x"), "--tile 'x' is not TX,TY"),
    ],
)
def test_bad_input_is_a_usage_error_and_writes_nothing(server, tmp_path, args, needle):
    out = tmp_path / "out"
    done = run_priormap("export", "--maptile", server.grpc_target, "--token", "reader", "--city", CITY,
                "--out", str(out), *args)  # fmt: skip
    assert done.returncode == 2 and needle in done.stderr
    assert not out.exists()


def test_a_refused_token_is_a_usage_error(server, tmp_path):
    done = run_priormap("export", "--maptile", server.grpc_target, "--token", "wrong", "--city", CITY,
                "--out", str(tmp_path / "out"))  # fmt: skip
    assert done.returncode == 2 and not (tmp_path / "out").exists()
