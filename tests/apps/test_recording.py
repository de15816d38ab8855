"""`priormap view` writes a Rerun recording of a real AV2 log (a copy of the fixture with small images): the
pose, the cameras with their images, the prior from a real local store, ground truth and predictions, all
on one timeline; the file is read back with Rerun's own reader."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.mapformat import TileKey
from priormap_apps.cli.main import main
from priormap_apps.evaluation.predictions import PredictionWriter
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore
from priormap_maptile.synthetic import synthetic_traversal
from tests.core.data.av2_fixture import LOG_ID, make_log_copy
from tests.services.maptile.conftest import ingest

SWEEPS = 3


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(dataset root, local store with a prior around the drive, predictions directory)."""
    root = make_log_copy(tmp_path_factory.mktemp("view"), split="val", extra_sweeps=SWEEPS - 1)
    reader = AV2Reader(root, "val", ReaderConfig(read_images=False, read_depth=False))
    timestamps = reader.lidar_timestamps(LOG_ID)
    x, y, _ = reader.city_T_ego(LOG_ID, timestamps[0]).translation
    centre = TileKey.of_point("PIT", float(x), float(y))
    tiles = [TileKey("PIT", centre.tx + dx, centre.ty + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    store = root / "map.zarr"
    service = MapTileService(MapStore(str(store), descriptor_dim=8))
    try:
        ingest(
            service, *synthetic_traversal(0, city="PIT", tiles=tiles, points_per_tile=500, descriptor_dim=8)
        )
    finally:
        service.close()
    predictions = root / "pred"
    with PredictionWriter(predictions, model="test", prior="none", split="val") as writer:
        for t in timestamps:
            sample = reader.read_sample(LOG_ID, t)
            boxes = sample.boxes
            assert boxes is not None and sample.map_polylines is not None
            writer.add_sample(LOG_ID, t)
            writer.add_detections(
                LOG_ID,
                t,
                boxes.center_m + 0.5,
                boxes.size_lwh_m,
                boxes.yaw_rad,
                boxes.category,
                np.full(len(boxes.yaw_rad), 0.9),
            )
            lines = sample.map_polylines
            writer.add_map(
                LOG_ID, t, lines.points_m.astype(np.float64), lines.labels, np.full(len(lines.labels), 0.8)
            )
    return root, store, predictions


def _rows_by_entity(path: Path) -> Counter[str]:
    from rerun.chunk import RrdReader

    rows: Counter[str] = Counter()
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    return rows


def _view(drive: tuple[Path, Path, Path], out: Path, capsys) -> int:
    """`priormap view` of the drive with its prior and predictions into `out`; the prior points logged."""
    root, store, predictions = drive
    args = ["view", "--data", str(root), "--split", "val", "--log", LOG_ID, "--store", str(store)]
    assert main([*args, "--predictions", str(predictions), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"{SWEEPS} sweeps, {SWEEPS * 7} images" in said
    prior_points = int(said.split(" images, ")[1].split(" prior")[0])
    assert prior_points > 0  # the prior was read and logged
    return prior_points


def test_a_drive_becomes_one_recording_on_one_timeline(drive, tmp_path: Path, capsys) -> None:
    out = tmp_path / "drive.rrd"
    _view(drive, out, capsys)
    rows = _rows_by_entity(out)
    for entity in (
        "world/ego",
        "world/ego_path",
        "world/ego/prior",
        "world/ego/truth/boxes",
        "world/ego/truth/map",
        "world/ego/pred/boxes",
        "world/ego/pred/map",
        "world/ego/cam/ring_front_center",
    ):
        assert rows[entity] >= SWEEPS, (entity, rows)
    assert rows["world/ego"] == SWEEPS
    from rerun.chunk import RrdReader

    assert len(RrdReader(out).blueprints()) == 1  # it opens on its layout: the 3D scene and the cameras


def test_bad_inputs_are_refused_before_anything_is_written(drive, tmp_path: Path) -> None:
    root, store, _ = drive
    out = tmp_path / "x.rrd"
    base = ["view", "--data", str(root), "--split", "val", "--out", str(out)]
    assert main([*base, "--log", "no-such-log"]) == 2
    assert main([*base, "--log", LOG_ID, "--interval", "0"]) == 2
    assert main([*base, "--log", LOG_ID, "--store", str(tmp_path / "none")]) == 2
    with pytest.raises(SystemExit) as usage:  # one prior source at a time: a usage error
        main([*base, "--log", LOG_ID, "--store", str(store), "--maptile", "127.0.0.1:1"])
    assert usage.value.code == 2
    assert not out.exists()


def test_the_same_drive_becomes_an_mcap_file_of_foxglove_messages(drive, tmp_path: Path, capsys) -> None:
    import base64
    import json

    from mcap.reader import make_reader

    from priormap_apps.recording_mcap import POINT_STRIDE

    out = tmp_path / "drive.mcap"
    prior_points = _view(drive, out, capsys)
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        messages = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
    assert schemas["/prior"] == "foxglove.PointCloud" and schemas["/tf"] == "foxglove.FrameTransform"
    assert schemas["/cam/ring_front_center/image"] == "foxglove.CompressedImage"
    assert schemas["/pred/boxes"] == schemas["/truth/map"] == "foxglove.SceneUpdate"
    per_topic = Counter(topic for topic, _, _ in messages)
    for topic in ("/prior", "/truth/boxes", "/truth/map", "/pred/boxes", "/pred/map", "/ego_path"):
        assert per_topic[topic] == SWEEPS, (topic, per_topic)
    assert per_topic["/tf"] == SWEEPS * 8  # city -> ego and ego -> each of the 7 cameras
    assert per_topic["/cam/ring_front_center/image"] == SWEEPS
    times = [t for _, t, _ in messages]
    assert times == sorted(times) and len(set(times)) == SWEEPS
    clouds = [m for topic, _, m in messages if topic == "/prior"]
    assert sum(len(base64.b64decode(c["data"])) for c in clouds) == prior_points * POINT_STRIDE
    assert all(c["point_stride"] == POINT_STRIDE and c["frame_id"] == "ego" for c in clouds)
    first = AV2Reader(drive[0], "val", ReaderConfig(read_images=False, read_depth=False)).read_sample(
        LOG_ID, times[0]
    )
    assert first.boxes is not None
    truth = next(m for topic, _, m in messages if topic == "/truth/boxes")["entities"][0]["cubes"]
    pred = next(m for topic, _, m in messages if topic == "/pred/boxes")["entities"][0]["cubes"]
    assert len(truth) == len(pred) == len(first.boxes.yaw_rad)
    shift = [pred[0]["pose"]["position"][k] - truth[0]["pose"]["position"][k] for k in "xyz"]
    np.testing.assert_allclose(shift, 0.5, atol=1e-9)  # the predictions were written 0.5 m off the truth


def test_an_output_that_is_neither_rrd_nor_mcap_is_refused(drive, tmp_path: Path) -> None:
    root, _, _ = drive
    out = tmp_path / "drive.bag"
    assert main(["view", "--data", str(root), "--split", "val", "--log", LOG_ID, "--out", str(out)]) == 2
    assert not out.exists()
