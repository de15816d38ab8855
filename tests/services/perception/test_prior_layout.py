"""The packed prior layout: the traversal-count channel from a compacted map to the map encoder."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from priormap.geometry import SE3
from priormap.mapformat import TileKey
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore
from priormap_maptile.synthetic import synthetic_revisit, synthetic_scene
from priormap_perception.model.config import MapEncoderConfig
from priormap_perception.model.presets import preset
from priormap_perception.prior import PriorLayout, ServicePriorProvider

D = 8
TILES = [TileKey("PIT", tx, ty) for tx in (-1, 0) for ty in (-1, 0)]


class _Sample:
    log_id = "a-log-in-no-store"
    city_name = "PIT"
    city_T_ego = SE3(np.eye(3), np.array([1.0, 2.0, 0.0]))
    timestamp_ns = 0


def test_layouts_put_the_count_between_rgb_and_the_descriptor() -> None:
    assert PriorLayout.of(None) == PriorLayout(0, False)
    plain = PriorLayout.of(MapEncoderConfig(descriptor_dim=16))
    counted = PriorLayout.of(MapEncoderConfig(descriptor_dim=16, use_traversal_count=True))
    geometry = PriorLayout.of(MapEncoderConfig(use_descriptor=False, use_traversal_count=True))
    assert (plain.width, plain.descriptor_start) == (23, 7)
    assert (counted.width, counted.descriptor_start) == (24, 8)
    assert (geometry.width, geometry.descriptor_dim) == (8, 0)
    assert counted.query_columns == ("xyz_ego", "confidence", "rgb", "traversal_count", "descriptor")
    assert geometry.query_columns == ("xyz_ego", "confidence", "rgb", "traversal_count")
    for encoder in (MapEncoderConfig(use_traversal_count=True), MapEncoderConfig(use_descriptor=False)):
        assert PriorLayout.of(encoder).width == 3 + encoder.point_channels  # what the encoder reads


def test_a_compacted_map_gives_each_voxel_its_traversal_count(tmp_path: Path) -> None:
    service = MapTileService(MapStore(str(tmp_path / "store"), descriptor_dim=D), cache_bytes=1 << 24)
    scenes = {t: synthetic_scene(t, 1500, D) for t in TILES}
    for i in range(4):
        meta, layers = synthetic_revisit(i, scenes, city="PIT")
        session = service.begin_traversal(meta)
        ids = [service.put_layer(session, tile, points).layer_id for tile, points in layers.items()]
        service.commit_traversal(session, ids)
    before = ServicePriorProvider(service, D, traversal_count=True)(_Sample())  # type: ignore[arg-type]
    assert np.allclose(before[:, 7], np.log1p(1.0))  # every traversal's own points: one each
    service.compact("PIT")
    counted = ServicePriorProvider(service, D, traversal_count=True)(_Sample())  # type: ignore[arg-type]
    plain = ServicePriorProvider(service, D)(_Sample())  # type: ignore[arg-type]
    counts = np.rint(np.expm1(counted[:, 7])).astype(int)
    assert counts.min() >= 1 and counts.max() == 4 and np.median(counts) > 1
    assert len(counted) < len(before)  # the merged voxels, not every point
    np.testing.assert_array_equal(counted[:, :7], plain[:, :7])
    np.testing.assert_array_equal(counted[:, 8:], plain[:, 7:])  # the descriptor moved by one column
    service.close()


def test_the_map_encoder_reads_the_count_channel() -> None:
    config = preset("tiny")
    assert config.map_encoder is not None
    config = dataclasses.replace(
        config, map_encoder=dataclasses.replace(config.map_encoder, use_traversal_count=True)
    )
    from priormap_perception.model.map_encoder import MapEncoder

    torch.manual_seed(0)
    encoder = MapEncoder(config.map_encoder, config.grid).eval()
    width = PriorLayout.of(config.map_encoder).width
    points = torch.rand(1, 500, width)
    points[..., :2] = points[..., :2] * 40 - 20
    mask = torch.ones(1, 500, dtype=torch.bool)
    once = points.clone()
    once[..., 7] = float(np.log1p(1.0))
    often = points.clone()
    often[..., 7] = float(np.log1p(50.0))
    with torch.no_grad():
        a, b = encoder(once, mask, 1), encoder(often, mask, 1)
    assert not torch.allclose(a, b)  # the count reaches the map BEV
    same = points.clone()
    same[..., width - 1] = 0.0  # ... and the layout's last column is the descriptor's last
    with torch.no_grad():
        assert not torch.allclose(encoder(points, mask, 1), encoder(same, mask, 1))
