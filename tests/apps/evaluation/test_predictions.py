"""The predictions directory contract: round trips, accepted encodings and errors naming file and column."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as pa_feather
import pyarrow.parquet as pa_parquet
import pytest

from priormap.errors import InvalidArgument, NotFound
from priormap_apps.evaluation.predictions import (
    FORMAT,
    PredictionMeta,
    PredictionWriter,
    read_predictions,
    write_predictions,
)
from priormap_apps.evaluation.predictions_detections import DETECTION_COLUMNS
from priormap_apps.evaluation.predictions_map import MapPredictions

from .helpers import LOG, TS, boxes


def _write_basic(directory: Path) -> Path:
    with PredictionWriter(directory, model="m1", prior="none", config={"lr": 0.1}, split="val") as w:
        w.add_detections(
            LOG, TS, np.array([[1.0, 2.0, 0.5]]), np.array([[4.0, 2.0, 1.5]]), np.array([np.pi / 2]),
            ["BUS"], np.array([0.9]), velocity_mps=np.array([[1.0, 0.5]]),
        )  # fmt: skip
        w.add_map(
            LOG, TS, np.zeros((2, 20, 2)) + np.arange(20)[None, :, None], ["divider", 2], np.array([0.7, 0.2])
        )
        w.add_sample(LOG, TS + 1)  # ran, predicted nothing
    return directory


def test_round_trip_keeps_values_and_lists_empty_samples(tmp_path: Path) -> None:
    p = read_predictions(_write_basic(tmp_path / "P"))
    assert p.meta.model == "m1" and p.meta.config == {"lr": 0.1} and p.meta.split == "val"
    assert p.sample_ids() == ((LOG, TS), (LOG, TS + 1))
    assert p.table_sample_ids() == {(LOG, TS)}
    det = p.detections
    assert det is not None
    assert list(det.columns) == [*DETECTION_COLUMNS, "vx_mps", "vy_mps"]
    assert det["timestamp_ns"].dtype == np.int64
    row = det.iloc[0]
    assert (row["category"], row["score"], row["tx_m"], row["length_m"]) == ("BUS", 0.9, 1.0, 4.0)
    assert row["qw"] == pytest.approx(np.cos(np.pi / 4)) and row["qz"] == pytest.approx(np.sin(np.pi / 4))
    m = p.map_elements
    assert m is not None and len(m) == 2
    assert m.label.tolist() == [1, 2] and m.score.tolist() == [0.7, 0.2]
    assert m.points_m[0].shape == (20, 2) and m.points_m[0][3].tolist() == [3.0, 3.0]
    # the stored points are flat lists of 2K values, as documented
    table = pa_feather.read_table(tmp_path / "P" / "map.feather")
    assert len(table.column("points_m")[0].as_py()) == 40
    assert json.loads((tmp_path / "P" / "meta.json").read_text())["format"] == FORMAT


def test_nested_pairs_and_parquet_are_accepted(tmp_path: Path) -> None:
    directory = tmp_path / "P"
    directory.mkdir()
    (directory / "meta.json").write_text(json.dumps(PredictionMeta(model="m", prior="none").to_json()))
    table = pa.table(
        {
            "log_id": [LOG, LOG],
            "timestamp_ns": pa.array([TS, TS], pa.int64()),
            "label": ["boundary", "ped_crossing"],
            "score": [0.5, 0.4],
            "points_m": [[[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]], [[5.0, 5.0], [6.0, 6.0]]],
        }
    )
    pa_parquet.write_table(table, directory / "map.parquet")
    m = read_predictions(directory).map_elements
    assert m is not None
    assert [p.shape for p in m.points_m] == [(3, 2), (2, 2)]
    assert m.points_m[0][2].tolist() == [2.0, 1.0]


def _replace(directory: Path, name: str, table: pa.Table) -> None:
    pa_feather.write_feather(table, directory / name)


def _map_table_directory(directory: Path, points_m: list[list[float]], coords_dim: bytes | None) -> Path:
    """A predictions directory whose map.feather holds flat `points_m` rows, as another producer may."""
    directory.mkdir()
    (directory / "meta.json").write_text(json.dumps(PredictionMeta(model="m", prior="none").to_json()))
    metadata = None if coords_dim is None else {b"coords_dim": coords_dim}
    points = pa.field("points_m", pa.list_(pa.float64()), metadata=metadata)
    table = pa.table(
        {
            "log_id": [LOG] * len(points_m),
            "timestamp_ns": pa.array([TS] * len(points_m), pa.int64()),
            "label": ["divider"] * len(points_m),
            "score": [0.5] * len(points_m),
            "points_m": pa.array(points_m, points.type),
        }
    )
    _replace(directory, "map.feather", table.set_column(4, points, table.column("points_m")))
    return directory


def test_a_flattened_3d_polyline_is_refused_not_read_as_2d(tmp_path: Path) -> None:
    xyz = np.stack([np.arange(20.0), np.zeros(20), np.full(20, 0.3)], axis=1)  # K = 20 (x, y, z) points
    directory = _map_table_directory(tmp_path / "P", [xyz.reshape(-1).tolist()], None)
    with pytest.raises(InvalidArgument, match=r"60 values are 30 \(x, y\) or 20 \(x, y, z\) points"):
        read_predictions(directory)
    odd = _map_table_directory(tmp_path / "Q", [xyz[:5].reshape(-1).tolist()], None)  # 15 values
    with pytest.raises(InvalidArgument, match=r"odd number of values \(15\)"):
        read_predictions(odd)
    declared = _map_table_directory(tmp_path / "R", [xyz.reshape(-1).tolist()], b"3")
    with pytest.raises(InvalidArgument, match="coords_dim='3'") as info:
        read_predictions(declared)
    assert info.value.field.endswith("map.feather:points_m")


def test_declared_2d_rows_of_6n_values_are_read(tmp_path: Path) -> None:
    # K = 3 (x, y) points are 6 values, as many as 2 (x, y, z) points: read only when declared 2-D.
    rows = [[0.0, 0.0, 1.0, 0.0, 2.0, 1.0], [5.0, 5.0, 6.0, 6.0]]
    with pytest.raises(InvalidArgument, match="row 0: 6 values are 3"):
        read_predictions(_map_table_directory(tmp_path / "P", rows, None))
    m = read_predictions(_map_table_directory(tmp_path / "Q", rows, b"2")).map_elements
    assert m is not None and [p.shape for p in m.points_m] == [(3, 2), (2, 2)]
    # The writer declares its tables 2-D, and the declaration survives a copy to parquet.
    written = tmp_path / "W"
    with PredictionWriter(written, model="m", prior="none") as writer:
        writer.add_map(LOG, TS, [np.reshape(rows[0], (3, 2))], ["divider"], np.array([0.5]))
    table = pa_feather.read_table(written / "map.feather")
    assert table.schema.field("points_m").metadata == {b"coords_dim": b"2"}
    pa_parquet.write_table(table, written / "map.parquet")
    (written / "map.feather").unlink()
    m = read_predictions(written).map_elements
    assert m is not None and m.points_m[0].tolist() == [[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]]


@pytest.mark.parametrize(
    ("mutate", "field", "words"),
    [
        (lambda f: f.drop(columns=["qw"]), "detections.feather:qw", "missing column"),
        (lambda f: f.assign(score=np.nan), "detections.feather:score", "NaN"),
        (lambda f: f.assign(category="car"), "detections.feather:category", "unknown AV2 categories"),
        (lambda f: f.assign(width_m=0.0), "detections.feather:width_m", "positive"),
        (lambda f: f.assign(qw=2.0), "detections.feather:qw", "unit quaternion"),
        (lambda f: f.assign(timestamp_ns=1.5), "detections.feather:timestamp_ns", "integer"),
        (lambda f: f.assign(speed=1.0), "detections.feather:speed", "unknown column"),
    ],
)
def test_bad_detections_name_file_and_column(tmp_path: Path, mutate, field: str, words: str) -> None:  # type: ignore[no-untyped-def]
    directory = _write_basic(tmp_path / "P")
    frame = pa_feather.read_table(directory / "detections.feather").to_pandas()
    _replace(directory, "detections.feather", pa.Table.from_pandas(mutate(frame), preserve_index=False))
    with pytest.raises(InvalidArgument) as info:
        read_predictions(directory)
    assert info.value.field.endswith(field)
    assert words in info.value.message


@pytest.mark.parametrize(
    ("column", "values", "words"),
    [
        ("label", ["lane", "divider"], "unknown labels"),
        ("points_m", [[0.0, 1.0, 2.0], [0.0, 0.0, 1.0, 1.0]], "odd number"),
        ("points_m", [[0.0, 1.0], [0.0, 0.0, 1.0, 1.0]], "at least 2 points"),
        ("points_m", [[0.0, 1.0, np.inf, 0.0], [0.0, 0.0, 1.0, 1.0]], "NaN or infinite"),
        ("score", [0.1, None], "NaN"),
    ],
)
def test_bad_map_tables_name_file_and_column(tmp_path: Path, column: str, values: list, words: str) -> None:  # type: ignore[type-arg]
    directory = _write_basic(tmp_path / "P")
    table = pa_feather.read_table(directory / "map.feather")
    index = table.column_names.index(column)
    _replace(directory, "map.feather", table.set_column(index, column, pa.array(values)))
    with pytest.raises(InvalidArgument) as info:
        read_predictions(directory)
    assert info.value.field.endswith(f"map.feather:{column}")
    assert words in info.value.message


def test_directory_level_errors(tmp_path: Path) -> None:
    with pytest.raises(NotFound):
        read_predictions(tmp_path / "missing")
    directory = _write_basic(tmp_path / "P")
    (directory / "meta.json").unlink()
    with pytest.raises(NotFound, match=r"meta\.json"):
        read_predictions(directory)
    directory = _write_basic(tmp_path / "Q")
    meta = json.loads((directory / "meta.json").read_text())
    meta["samples"] = [{"log_id": LOG, "timestamp_ns": TS + 1}]
    (directory / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(InvalidArgument, match="not listed"):
        read_predictions(directory)
    meta["format"] = "something/0"
    (directory / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(InvalidArgument) as info:
        read_predictions(directory)
    assert info.value.field.endswith("meta.json:format")
    directory = _write_basic(tmp_path / "R")
    pa_parquet.write_table(pa_feather.read_table(directory / "map.feather"), directory / "map.parquet")
    with pytest.raises(InvalidArgument, match="keep one"):
        read_predictions(directory)


def test_writer_validates_before_writing(tmp_path: Path) -> None:
    bad = boxes([[0, 0, 0]], category="NOT_A_CLASS")
    with pytest.raises(InvalidArgument, match="category"):
        write_predictions(tmp_path / "P", PredictionMeta(model="m", prior="none"), bad)
    assert not (tmp_path / "P" / "meta.json").exists()
    with pytest.raises(InvalidArgument, match="prior"):
        PredictionMeta(model="m", prior="")
    empty = MapPredictions.empty()
    out = write_predictions(
        tmp_path / "E", PredictionMeta(model="m", prior="none", samples=((LOG, TS),)), None, empty
    )
    p = read_predictions(out)
    assert p.detections is None and p.map_elements is not None and len(p.map_elements) == 0
    assert p.sample_ids() == ((LOG, TS),)
