"""Sample indices on the real fixture log (no images) and on copies of it with images."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest
from av2.datasets.sensor.av2_sensor_dataloader import AV2SensorDataLoader

from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.data.samples import RING_CAMERAS
from priormap.data.splits import PROTOCOL_SKIPPED_LOGS, SampleKey, build_index, protocol_index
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


def test_protocol_index_counts_every_fifth_synchronised_sweep_across_logs(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path, split="val", extra_sweeps=10)
    other, skipped = "b5e1c9d0-0000-3000-8000-000000000000", sorted(PROTOCOL_SKIPPED_LOGS)[0]
    for log_id in (other, skipped):
        shutil.copytree(root / "val" / LOG_ID, root / "val" / log_id)
    sweeps = AV2Reader(root, "val").lidar_timestamps(LOG_ID)  # 11 sweeps, every log alike
    drop_image(root, "val", LOG_ID, "ring_front_center", sweeps[2])
    drop_image(root, "val", LOG_ID, "ring_rear_right", sweeps[7])
    reader = AV2Reader(root, "val", NO_IMAGES)
    assert reader.log_ids() == sorted([LOG_ID, other, skipped])

    # The rule written out with av2's loader: all ring images found, logs concatenated, every 5th.
    loader = AV2SensorDataLoader(root / "val", root / "val")

    def synchronised(log_id: str) -> list[SampleKey]:
        return [
            SampleKey("val", log_id, t)
            for t in loader.get_ordered_log_lidar_timestamps(log_id)
            if all(loader.get_closest_img_fpath(log_id, cam, t) for cam in RING_CAMERAS)
            and loader.get_closest_lidar_fpath(log_id, t)
        ]

    expected = (synchronised(LOG_ID) + synchronised(other))[::5]
    assert len(synchronised(LOG_ID)) == 9
    assert protocol_index(reader) == expected  # the skipped log is left out
    # LOG_ID keeps 9 sweeps, so `other`'s first sample is its 2nd sweep, not its 1st as per log
    assert [k.timestamp_ns for k in expected if k.log_id == other] == sweeps[1::5]
    assert protocol_index(reader) != build_index(reader, [LOG_ID, other], with_images=True)
    assert protocol_index(reader, [other, LOG_ID]) == (synchronised(other) + synchronised(LOG_ID))[::5]
    assert protocol_index(reader, [skipped, LOG_ID], interval=1) == synchronised(LOG_ID)
    with pytest.raises(NotFound):
        protocol_index(reader, ["missing-log"])
