"""Sample indices on the real fixture log (no images) and on copies of it with images."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader

from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.data.splits import SampleKey, build_index
from priormap.errors import NotFound

from .av2_fixture import FIXTURE_ROOT, FIXTURE_SPLIT, LIDAR_TS, LOG_ID, make_log_copy

NO_IMAGES = ReaderConfig(read_images=False, read_depth=False)


def drop_image(root: Path, split: str, log_id: str, camera: str, sweep_ns: int) -> None:
    """Delete the image av2 pairs with `sweep_ns` for `camera`: that sweep is then badly synchronised."""
    loader = AV2SensorDataLoader(root / split, root / split)
    path = loader.get_closest_img_fpath(log_id, camera, sweep_ns)
    assert path is not None
    path.unlink()


def test_index_of_a_log_without_images(caplog: pytest.LogCaptureFixture) -> None:
    # Read without images, the real fixture log gives its one sweep.
    assert build_index(AV2Reader(FIXTURE_ROOT, FIXTURE_SPLIT, NO_IMAGES)) == [
        SampleKey(FIXTURE_SPLIT, LOG_ID, LIDAR_TS)
    ]
    assert "lack an image" not in caplog.text
    # A reader that reads images: listed as before, with a warning that says why it will fail.
    reader = AV2Reader(FIXTURE_ROOT, FIXTURE_SPLIT)
    with caplog.at_level(logging.WARNING):
        assert build_index(reader) == [SampleKey(FIXTURE_SPLIT, LOG_ID, LIDAR_TS)]
    assert f"log {LOG_ID}: 1 of 1 sweeps lack an image" in caplog.text
    # Asked for samples with images: left out of the whole split, refused when listed.
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert build_index(reader, with_images=True) == []
    assert "the log is left out" in caplog.text
    with pytest.raises(NotFound, match="no LiDAR sweep has an image of every ring camera"):
        build_index(reader, [LOG_ID], with_images=True)


def test_index_with_images_leaves_out_badly_synchronised_sweeps(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path, extra_sweeps=10)
    sweeps = AV2Reader(root, "train").lidar_timestamps(LOG_ID)
    drop_image(root, "train", LOG_ID, "ring_side_left", sweeps[5])
    reader = AV2Reader(root, "train")
    assert [reader.has_ring_images(LOG_ID, t) for t in sweeps] == [t != sweeps[5] for t in sweeps]
    with pytest.raises(NotFound, match="ring_side_left"):
        reader.read_sample(LOG_ID, sweeps[5])
    kept = [t for t in sweeps if t != sweeps[5]]
    assert [k.timestamp_ns for k in build_index(reader, with_images=True)] == [kept[0], kept[5]]
    assert [k.timestamp_ns for k in build_index(reader)] == sweeps[::5]  # every sweep, as before
