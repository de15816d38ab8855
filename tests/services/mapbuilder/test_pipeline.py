"""The construction pipeline on a tiny synthetic world, and its writes into a real map-tile process."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from priormap.mapformat import TILE_SIZE_M
from priormap.row_bands import is_stored_order
from priormap_client.maptile import MapTileClient
from priormap_mapbuilder.builder import BuilderEnvironment, IngestOptions, LayerWriter, build_drive
from priormap_mapbuilder.drive import Drive, DriveConfig
from priormap_mapbuilder.features.none import NoFeatures
from priormap_mapbuilder.features.oracle_semantic import OracleSemantic
from priormap_mapbuilder.pipeline import BuildConfig, TraversalBuilder
from priormap_mapbuilder.reconstruction.oracle import OracleBackend, OracleConfig, read_synthetic_depth
from tests.services.mapbuilder.conftest import CAMS
from tests.support.procs import MapTileProcess

MOVABLE_CLASSES = (12, 13, 14, 15)  # vehicle, bus, pedestrian, cyclist in world.json


def _drive(log_dir: Path, **kwargs: object) -> Drive:
    return Drive(log_dir, DriveConfig(cameras=CAMS, frames_per_chunk=3, **kwargs))  # type: ignore[arg-type]


def test_oracle_with_unknown_scale_is_aligned_to_metres(log_dirs: list[Path]) -> None:
    built = TraversalBuilder(OracleBackend(OracleConfig(scale=4.0)), NoFeatures()).build(_drive(log_dirs[0]))
    c = built.counts
    assert c.chunks == 2 and c.views == 2 * 3 * 3
    assert c.alpha_min == pytest.approx(4.0, rel=1e-9) and c.alpha_max == pytest.approx(4.0, rel=1e-9)
    # Metric points agree with the LiDAR (pixel quantisation of slanted surfaces costs ~1 %).
    assert c.lidar_points > 1000 and c.lidar_median_abs_rel < 0.03
    assert c.points_in >= c.kept_confidence >= c.kept_consistent >= c.kept_range >= c.kept_dynamic > 0
    assert 0 < c.voxels_out <= c.kept_dynamic
    assert sum(p.point_count for p in built.layers.values()) == c.voxels_out
    for tile, points in built.layers.items():
        points.check_in_tile(tile)
        assert is_stored_order(points.xyz_city, tile.ty)  # 5 m bands of y, x-sorted inside
        assert points.descriptor_dim == 64 and not points.descriptor.any()
        assert tile.city == "SYN"
    assert built.meta.traversal_id == log_dirs[0].name and built.meta.reconstruction_backend == "oracle"


def test_unscaled_oracle_without_alignment_would_be_wrong(log_dirs: list[Path]) -> None:
    # The same points projected with a wrong alpha do not match the LiDAR: the check above can fail.
    drive = _drive(log_dirs[0], max_frames=3)
    built = TraversalBuilder(OracleBackend(OracleConfig(scale=4.0)), NoFeatures(), BuildConfig()).build(drive)
    assert built.counts.lidar_median_abs_rel < 0.03
    chunk = next(drive.chunks())
    recon = OracleBackend(OracleConfig(scale=4.0)).reconstruct(chunk)
    z = recon.local_points_m[0][..., 2]
    gt = read_synthetic_depth(chunk.views[0])
    valid = gt > 0
    assert np.median(np.abs(z[valid] * 4.0 - gt[valid]) / gt[valid]) < 1e-3
    assert np.median(np.abs(z[valid] - gt[valid]) / gt[valid]) > 0.7


def test_dynamic_masking_removes_vehicles_and_pedestrians(log_dirs: list[Path]) -> None:
    drive = _drive(log_dirs[0])
    masked = TraversalBuilder(OracleBackend(), OracleSemantic()).build(drive)
    unmasked = TraversalBuilder(OracleBackend(), OracleSemantic(), BuildConfig(mask_dynamic=False)).build(
        drive
    )

    def movable_mass(layers: dict) -> float:  # type: ignore[type-arg]
        desc = np.concatenate([p.descriptor.astype(np.float64) for p in layers.values()])
        return float(desc[:, list(MOVABLE_CLASSES)].sum() / desc.sum())

    assert unmasked.counts.kept_dynamic == unmasked.counts.kept_range
    assert masked.counts.kept_dynamic < masked.counts.kept_range
    before, after = movable_mass(unmasked.layers), movable_mass(masked.layers)
    assert before > 0.005
    assert after < 0.1 * before
    # Descriptors are class histograms: each voxel's one-hot mean sums to 1.
    desc = next(iter(masked.layers.values())).descriptor.astype(np.float64)
    np.testing.assert_allclose(desc.sum(axis=1), 1.0, atol=2e-3)
    assert masked.meta.feature_backend == "oracle-semantic" and masked.meta.pca_basis_version == ""


def test_filters_follow_the_config(log_dirs: list[Path]) -> None:
    drive = _drive(log_dirs[0], max_frames=3)
    near = TraversalBuilder(OracleBackend(), NoFeatures(), BuildConfig(max_range_m=10.0)).build(drive)
    far = TraversalBuilder(OracleBackend(), NoFeatures(), BuildConfig(max_range_m=60.0)).build(drive)
    assert near.counts.kept_range < far.counts.kept_range
    assert near.counts.kept_confidence == far.counts.kept_confidence
    # every stored point lies within 10 m (+ half a voxel diagonal) of some camera of the chunk
    cams = np.stack([v.city_T_cam.translation for v in next(drive.chunks()).views])
    xyz = np.concatenate([p.xyz_city for p in near.layers.values()]).astype(np.float64)
    d = np.min(np.linalg.norm(xyz[:, None, :] - cams[None], axis=-1), axis=1)
    assert d.max() <= 10.0 + 0.2


def test_ingest_into_a_real_maptile_process_and_reingest_replaces(
    log_dirs: list[Path], maptile: MapTileProcess, tmp_path: Path
) -> None:
    env = BuilderEnvironment(data_roots=(log_dirs[0].parent.parent,), pca_dir=tmp_path / "pca")
    options = IngestOptions(
        reconstruction="oracle", features="oracle-semantic", cameras=CAMS, frames_per_chunk=3
    )
    built = build_drive(log_dirs[0], options, env)
    writer = LayerWriter(maptile.grpc_target)
    first = writer.write(built)
    with MapTileClient(maptile.grpc_target) as client:
        listed = client.list_traversals()
        assert [t.meta.traversal_id for t in listed] == [log_dirs[0].name]
        meta = listed[0].meta
        assert (meta.feature_backend, meta.reconstruction_backend) == ("oracle-semantic", "oracle")
        assert listed[0].point_count == sum(p.point_count for p in built.layers.values())
        assert {(t.tx, t.ty) for t in listed[0].tiles} == {(k.tx, k.ty) for k in built.layers}
        second = writer.write(build_drive(log_dirs[0], options, env))
        listed = client.list_traversals()
        assert len(listed) == 1 and second["version"] != first["version"]
        # the other drive adds a traversal
        writer.write(build_drive(log_dirs[1], options, env))
        assert len(client.list_traversals()) == 2


def test_tile_assignment_uses_the_stored_float32_values(log_dirs: list[Path]) -> None:
    built = TraversalBuilder(OracleBackend(), NoFeatures()).build(_drive(log_dirs[1], max_frames=3))
    for tile, points in built.layers.items():
        x = points.xyz_city[:, 0].astype(np.float64)
        assert np.all(np.floor(x / TILE_SIZE_M) == tile.tx)
        assert math.isfinite(float(points.confidence.astype(np.float32).mean()))
