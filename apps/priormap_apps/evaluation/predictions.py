"""The predictions directory `P/`: the contract between producers (model, replay client) and `priormap eval`.

Layout (format `priormap-predictions/1`)::

    P/
      meta.json            required; written last, so a directory without it is incomplete
      detections.feather   optional; one row per 3D box
      map.feather          optional (or map.parquet, not both); one row per predicted map polyline

At least one of the two tables must be present. Every row belongs to a *sample*: one LiDAR sweep of a
log, keyed by `(log_id, timestamp_ns)` where `timestamp_ns` is the sweep's LiDAR timestamp (the AV2
sample key). All geometry is in the **ego frame at that timestamp** (AV2: x forward, y left, z up),
metres and radians. The columns of each table are documented with it: `predictions_detections`
(`detections.feather`) and `predictions_map` (the map table).

`meta.json`: ``{"format": "priormap-predictions/1", "model": str, "prior": str, "config": {...},
"split": str, "samples": [{"log_id": str, "timestamp_ns": int}, ...] | null, "notes": str}``.
`model` names the checkpoint or method; `prior` names the prior used ("none" for a run without one,
else e.g. the store, feature backend and its version); `config` is free-form JSON of the run. `samples`
lists every sample the producer ran on, including samples where it predicted nothing; it is the
evaluated set (when null, the set is the samples that appear in the tables). Every table row must
belong to a listed sample.

Errors in any file raise `priormap.errors.InvalidArgument` whose field is `<file>:<column>`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.feather as pa_feather
import pyarrow.parquet as pa_parquet

from priormap.data.samples import MAP_CLASSES
from priormap.errors import InvalidArgument, NotFound
from priormap.typing import NDArrayF64, NDArrayI64
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_detections import (
    detection_sample_ids,
    detections_frame,
    validate_detections,
)
from priormap_apps.evaluation.predictions_map import MapPredictions, validate_map

FORMAT: Final = "priormap-predictions/1"
META_FILE: Final = "meta.json"
DETECTIONS_FILE: Final = "detections.feather"
MAP_FILES: Final = ("map.feather", "map.parquet")


@dataclass(frozen=True)
class PredictionMeta:
    """The run description stored in `meta.json`.

    Attributes:
        model: checkpoint or method name.
        prior: the prior map used; "none" for a run without one.
        config: free-form JSON-serialisable run configuration.
        split: dataset split the predictions are for ("" when unknown).
        samples: every sample the producer ran on (the evaluated set), or None for "the samples that
            appear in the tables".
        notes: free text.
    """

    model: str
    prior: str
    config: Mapping[str, Any] = field(default_factory=dict)
    split: str = ""
    samples: tuple[SampleId, ...] | None = None
    notes: str = ""

    def __post_init__(self) -> None:
        if not self.model:
            raise InvalidArgument("meta.model", "must be a non-empty string")
        if not self.prior:
            raise InvalidArgument("meta.prior", 'must be a non-empty string ("none" without a prior)')
        if self.samples is not None and len(set(self.samples)) != len(self.samples):
            raise InvalidArgument("meta.samples", "lists a sample twice")
        try:
            json.dumps(dict(self.config))
        except (TypeError, ValueError) as exc:
            raise InvalidArgument("meta.config", f"is not JSON-serialisable: {exc}") from exc

    def to_json(self) -> dict[str, Any]:
        """The `meta.json` object."""
        return {
            "format": FORMAT,
            "model": self.model,
            "prior": self.prior,
            "config": dict(self.config),
            "split": self.split,
            "samples": (
                None
                if self.samples is None
                else [{"log_id": log, "timestamp_ns": int(ts)} for log, ts in self.samples]
            ),
            "notes": self.notes,
        }

    @classmethod
    def from_json(cls, data: object, source: str) -> PredictionMeta:
        """Parse and validate a `meta.json` object (`source` names the file in errors)."""
        if not isinstance(data, dict):
            raise InvalidArgument(source, "must hold a JSON object")
        if data.get("format") != FORMAT:
            raise InvalidArgument(f"{source}:format", f"expected {FORMAT!r}, got {data.get('format')!r}")
        for key in ("model", "prior"):
            if not isinstance(data.get(key), str) or not data[key]:
                raise InvalidArgument(f"{source}:{key}", "must be a non-empty string")
        config = data.get("config", {})
        if not isinstance(config, dict):
            raise InvalidArgument(f"{source}:config", "must be a JSON object")
        samples: tuple[SampleId, ...] | None = None
        raw = data.get("samples")
        if raw is not None:
            if not isinstance(raw, list):
                raise InvalidArgument(f"{source}:samples", "must be a list or null")
            parsed = []
            for i, item in enumerate(raw):
                if (
                    not isinstance(item, dict)
                    or not isinstance(item.get("log_id"), str)
                    or not isinstance(item.get("timestamp_ns"), int)
                    or isinstance(item.get("timestamp_ns"), bool)
                ):
                    raise InvalidArgument(
                        f"{source}:samples", f"item {i} must be {{'log_id': str, 'timestamp_ns': int}}"
                    )
                parsed.append((item["log_id"], int(item["timestamp_ns"])))
            samples = tuple(parsed)
        try:
            return cls(
                model=data["model"],
                prior=data["prior"],
                config=config,
                split=str(data.get("split", "")),
                samples=samples,
                notes=str(data.get("notes", "")),
            )
        except InvalidArgument as exc:
            raise InvalidArgument(f"{source}:{exc.field.removeprefix('meta.')}", exc.message) from exc


@dataclass(frozen=True)
class Predictions:
    """A validated predictions directory.

    Attributes:
        directory: where it was read from.
        meta: the run description.
        detections: (M, 14+) validated detections table (None when the directory has none), with
            `log_id` and `category` as Python strings and `timestamp_ns` int64.
        map_elements: the map predictions (None when the directory has none).
    """

    directory: Path
    meta: PredictionMeta
    detections: pd.DataFrame | None
    map_elements: MapPredictions | None

    def table_sample_ids(self) -> set[SampleId]:
        """The samples that appear in either table."""
        ids: set[SampleId] = set()
        if self.detections is not None:
            ids |= detection_sample_ids(self.detections)
        if self.map_elements is not None:
            ids |= self.map_elements.sample_ids()
        return ids

    def sample_ids(self) -> tuple[SampleId, ...]:
        """The evaluated samples: `meta.samples` when listed, else those in the tables; sorted."""
        if self.meta.samples is not None:
            return tuple(sorted(self.meta.samples))
        return tuple(sorted(self.table_sample_ids()))


# ------------------------------------------------------------------------------------------ reading


def _read_arrow(path: Path) -> pa.Table:
    try:
        if path.suffix == ".parquet":
            return pa_parquet.read_table(path)
        return pa_feather.read_table(path)
    except (OSError, pa.ArrowException, ValueError) as exc:
        raise InvalidArgument(str(path), f"cannot read table: {exc}") from exc


def read_predictions(directory: Path) -> Predictions:
    """Read and validate a predictions directory.

    Raises:
        NotFound: the directory or its `meta.json` does not exist.
        InvalidArgument: a file is unreadable or breaks the contract; the field names the file and
            column. Rows of samples not in `meta.samples` are rejected.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise NotFound(str(directory), "predictions directory not found")
    meta_path = directory / META_FILE
    if not meta_path.is_file():
        raise NotFound(str(meta_path), "predictions directory has no meta.json (incomplete or not one)")
    try:
        raw = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidArgument(str(meta_path), f"cannot read JSON: {exc}") from exc
    meta = PredictionMeta.from_json(raw, str(meta_path))

    detections = None
    det_path = directory / DETECTIONS_FILE
    if det_path.exists():
        detections = validate_detections(_read_arrow(det_path).to_pandas(), str(det_path))

    map_paths = [directory / name for name in MAP_FILES if (directory / name).exists()]
    if len(map_paths) > 1:
        raise InvalidArgument(str(directory), f"both {MAP_FILES[0]} and {MAP_FILES[1]}; keep one")
    map_elements = validate_map(_read_arrow(map_paths[0]), str(map_paths[0])) if map_paths else None
    if detections is None and map_elements is None:
        raise InvalidArgument(str(directory), f"holds neither {DETECTIONS_FILE} nor a map table")

    predictions = Predictions(directory, meta, detections, map_elements)
    if meta.samples is not None:
        listed = set(meta.samples)
        tables: list[tuple[Path, set[SampleId]]] = []
        if detections is not None:
            tables.append((det_path, detection_sample_ids(detections)))
        if map_elements is not None:
            tables.append((map_paths[0], map_elements.sample_ids()))
        for path, keys in tables:
            stray = sorted(keys - listed)
            if stray:
                raise InvalidArgument(
                    f"{path}:timestamp_ns", f"sample {stray[0]} is not listed in meta.json samples"
                )
    return predictions


# ------------------------------------------------------------------------------------------ writing


def _write_atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)


def write_predictions(
    directory: Path,
    meta: PredictionMeta,
    detections: pd.DataFrame | None = None,
    map_elements: MapPredictions | None = None,
) -> Path:
    """Validate and write a predictions directory (tables first, `meta.json` last, each atomically).

    Args:
        directory: created if missing; existing prediction files in it are replaced.
        meta: the run description.
        detections: rows as in `detections_frame` (None: no detection table).
        map_elements: map predictions (None: no map table).

    Returns:
        The directory.

    Raises:
        InvalidArgument: nothing to write, or a table breaks the contract.
    """
    directory = Path(directory)
    if detections is None and map_elements is None:
        raise InvalidArgument("predictions", "nothing to write: no detections and no map elements")
    det = validate_detections(detections, DETECTIONS_FILE) if detections is not None else None
    table = map_elements.to_table() if map_elements is not None else None
    if table is not None:
        validate_map(table, MAP_FILES[0])
    if meta.samples is not None:
        listed = set(meta.samples)
        keys: set[SampleId] = set()
        if det is not None:
            keys |= detection_sample_ids(det)
        if map_elements is not None:
            keys |= map_elements.sample_ids()
        stray = sorted(keys - listed)
        if stray:
            raise InvalidArgument("meta.samples", f"sample {stray[0]} has predictions but is not listed")
    directory.mkdir(parents=True, exist_ok=True)
    (directory / META_FILE).unlink(missing_ok=True)  # the directory is incomplete until meta.json exists
    for name in (DETECTIONS_FILE, *MAP_FILES):
        (directory / name).unlink(missing_ok=True)
    if det is not None:
        arrow = pa.Table.from_pandas(det, preserve_index=False)
        _write_atomic(directory / DETECTIONS_FILE, lambda p: pa_feather.write_feather(arrow, p))
    if table is not None:
        _write_atomic(directory / MAP_FILES[0], lambda p: pa_feather.write_feather(table, p))
    text = json.dumps(meta.to_json(), indent=1)
    _write_atomic(directory / META_FILE, lambda p: p.write_text(text))
    return directory


class PredictionWriter:
    """Collects predictions sample by sample and writes the directory on `close()`.

    Every `add_*` call records its sample in `meta.samples`, so a sample with no boxes or no elements
    still counts (its ground truth becomes false negatives); call `add_sample` for a sample where the
    producer output nothing at all.
    """

    def __init__(
        self,
        directory: Path,
        model: str,
        prior: str,
        config: Mapping[str, Any] | None = None,
        split: str = "",
        notes: str = "",
    ) -> None:
        self.directory = Path(directory)
        self._meta = PredictionMeta(
            model=model, prior=prior, config=dict(config or {}), split=split, notes=notes
        )
        self._samples: dict[SampleId, None] = {}
        self._frames: list[pd.DataFrame] = []
        self._map_rows: list[tuple[str, int, int, float, NDArrayF64]] = []
        self._any_detections = False
        self._any_map = False

    def add_sample(self, log_id: str, timestamp_ns: int) -> None:
        """Record that the producer ran on this sample."""
        self._samples[(str(log_id), int(timestamp_ns))] = None

    def add_detections(
        self,
        log_id: str,
        timestamp_ns: int,
        center_m: NDArrayF64,
        size_lwh_m: NDArrayF64,
        yaw_rad: NDArrayF64,
        category: Sequence[str],
        score: NDArrayF64,
        velocity_mps: NDArrayF64 | None = None,
    ) -> None:
        """Add the boxes of one sample (arguments as in `detections_frame`)."""
        self.add_sample(log_id, timestamp_ns)
        self._any_detections = True
        frame = detections_frame(
            log_id, timestamp_ns, center_m, size_lwh_m, yaw_rad, category, score, velocity_mps
        )
        if len(frame):
            self._frames.append(frame)

    def add_map(
        self,
        log_id: str,
        timestamp_ns: int,
        points_m: Iterable[NDArrayF64],
        labels: Sequence[int | str] | NDArrayI64,
        scores: NDArrayF64,
    ) -> None:
        """Add the map elements of one sample.

        Args:
            log_id: the sample's log.
            timestamp_ns: the sample's LiDAR timestamp.
            points_m: P polylines, each (K, 2) ego-frame (x, y), e.g. one (P, K, 2) array.
            labels: P class names or indices into `MAP_CLASSES` (a list or an int array).
            scores: (P,) confidences.
        """
        self.add_sample(log_id, timestamp_ns)
        self._any_map = True
        polylines = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points_m]
        score = np.asarray(scores, dtype=np.float64).reshape(-1)
        if not (len(polylines) == len(labels) == len(score)):
            raise InvalidArgument(
                "labels", f"{len(polylines)} polylines, {len(labels)} labels, {len(score)} scores"
            )
        for xy, label, s in zip(polylines, labels, score, strict=True):
            if isinstance(label, str):
                if label not in MAP_CLASSES:
                    raise InvalidArgument("labels", f"unknown map class {label!r}")
                index = MAP_CLASSES.index(label)
            else:
                index = int(label)
                if not 0 <= index < len(MAP_CLASSES):
                    raise InvalidArgument("labels", f"class index {index} outside [0, {len(MAP_CLASSES)})")
            self._map_rows.append((str(log_id), int(timestamp_ns), index, float(s), xy))

    def close(self) -> Path:
        """Validate and write everything; returns the directory."""
        meta = dataclasses.replace(self._meta, samples=tuple(self._samples))
        detections = None
        if self._any_detections:
            detections = (
                pd.concat(self._frames, ignore_index=True)
                if self._frames
                else detections_frame("", 0, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), [], np.zeros(0))
            )
        map_elements = None
        if self._any_map:
            rows = self._map_rows
            map_elements = MapPredictions(
                log_id=tuple(r[0] for r in rows),
                timestamp_ns=np.asarray([r[1] for r in rows], dtype=np.int64),
                label=np.asarray([r[2] for r in rows], dtype=np.int64),
                score=np.asarray([r[3] for r in rows], dtype=np.float64),
                points_m=tuple(r[4] for r in rows),
            )
        if detections is None and map_elements is None:
            detections = detections_frame(
                "", 0, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), [], np.zeros(0)
            )
        return write_predictions(self.directory, meta, detections, map_elements)

    def __enter__(self) -> PredictionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()
