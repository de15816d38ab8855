"""Helpers of the evaluation tests: hand-made box tables, fixture ground truth, small map stores."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from priormap.data.av2_reader import AV2Reader
from priormap.data.mapgt import MapGTConfig, map_polylines
from priormap.mapformat import LayerPoints, TileKey, TraversalMeta
from priormap_apps.evaluation.predictions import PredictionWriter
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.evaluation.predictions_detections import detections_frame
from priormap_apps.evaluation.predictions_map import MapPredictions
from tests.core.data.av2_fixture import FIXTURE_ROOT, FIXTURE_SPLIT, LOG_ID, annotated_timestamps

LOG = "log-a"
TS = 1_000_000_000
FIXTURE_SAMPLES = [(LOG_ID, t) for t in annotated_timestamps()[::25][:6]]


def map_predictions(rows: Sequence[tuple[SampleId, int, float, np.ndarray]]) -> MapPredictions:
    """Map predictions from (sample, class index, score, (K, 2) polyline) rows."""
    return MapPredictions(
        log_id=tuple(r[0][0] for r in rows),
        timestamp_ns=np.array([r[0][1] for r in rows], dtype=np.int64),
        label=np.array([r[1] for r in rows], dtype=np.int64),
        score=np.array([r[2] for r in rows], dtype=np.float64),
        points_m=tuple(r[3] for r in rows),
    )


def boxes(
    centers: Sequence[Sequence[float]],
    category: str | Sequence[str] = "REGULAR_VEHICLE",
    scores: Sequence[float] | None = None,
    size: Sequence[float] = (4.0, 2.0, 1.5),
    yaw: float = 0.0,
    log_id: str = LOG,
    timestamp_ns: int = TS,
    gt: bool = False,
) -> pd.DataFrame:
    """A detections (or, with gt=True, ground-truth) table of boxes at `centers`."""
    center = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    n = len(center)
    categories = [category] * n if isinstance(category, str) else list(category)
    frame = detections_frame(
        log_id,
        timestamp_ns,
        center,
        np.tile(np.asarray(size, dtype=np.float64), (n, 1)),
        np.full(n, yaw),
        categories,
        np.ones(n) if scores is None else np.asarray(scores, dtype=np.float64),
    )
    if gt:
        frame = frame.drop(columns=["score"])
        frame["num_interior_pts"] = np.full(n, 10, dtype=np.int64)
    return frame


def fixture_reader() -> AV2Reader:
    return AV2Reader(FIXTURE_ROOT, FIXTURE_SPLIT)


def write_oracle_predictions(
    directory: Path,
    samples: Sequence[tuple[str, int]],
    prior: str = "none",
    box_shift_m: Sequence[float] = (0.0, 0.0, 0.0),
    map_shift_m: float = 0.0,
) -> Path:
    """Predictions made from the fixture's ground truth (evaluated boxes only; 20-point map elements)."""
    reader = fixture_reader()
    with PredictionWriter(directory, model="oracle", prior=prior, split=FIXTURE_SPLIT) as writer:
        for log_id, ts in samples:
            b = reader.boxes(log_id, ts)
            assert b is not None
            keep = b.num_interior_pts > 0
            writer.add_detections(
                log_id,
                ts,
                b.center_m[keep] + np.asarray(box_shift_m),
                b.size_lwh_m[keep],
                b.yaw_rad[keep],
                [c for c, k in zip(b.category, keep, strict=True) if k],
                np.linspace(1.0, 0.5, int(keep.sum())),
            )
            elements = map_polylines(reader.vector_map(log_id), reader.city_T_ego(log_id, ts), MapGTConfig())
            writer.add_map(
                log_id,
                ts,
                elements.points_m + np.float32(map_shift_m),
                elements.labels,
                np.ones(len(elements)),
            )
    return directory


def layer(tile: TileKey, n: int = 4) -> LayerPoints:
    """A tiny valid layer inside `tile`."""
    x0, y0, _, _ = tile.bounds_m
    xyz = np.stack([x0 + np.linspace(1, 40, n), y0 + np.linspace(1, 40, n), np.zeros(n)], axis=1)
    return LayerPoints(
        xyz_city=xyz.astype(np.float32),
        confidence=np.full(n, 0.9, dtype=np.float16),
        rgb=np.zeros((n, 3), dtype=np.uint8),
        descriptor=np.zeros((n, 8), dtype=np.float16),
    )


def ingest(service: object, traversal_id: str, log_id: str, tiles: Sequence[TileKey]) -> None:
    """Write and commit one traversal with one small layer per tile into a `MapTileService`."""
    meta = TraversalMeta(
        traversal_id=traversal_id,
        log_id=log_id,
        city=tiles[0].city,
        start_time_ns=0,
        end_time_ns=1,
        descriptor_dim=8,
    )
    session = service.begin_traversal(meta)  # type: ignore[attr-defined]
    ids = [service.put_layer(session, t, layer(t)).layer_id for t in tiles]  # type: ignore[attr-defined]
    service.commit_traversal(session, ids)  # type: ignore[attr-defined]
