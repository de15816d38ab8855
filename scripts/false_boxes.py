"""Where a run's best-scored false boxes lie: near an annotated box the evaluator leaves out, or not.

    .venv/bin/python scripts/false_boxes.py PREDICTIONS WORLD [SPLIT]

PREDICTIONS is a `priormap predict --out`, WORLD its dataset root (SPLIT: val). A box is false here when
no evaluated box of its class (at least one LiDAR point inside, within 50 m) lies within 2 m of it. For
the best-scored 500 / 1,000 / 2,000 boxes and all of them: how many are false, and the share of those
within 2 m of an annotated box of their class that holds no LiDAR point (av2's evaluator drops it, so
a box there counts false however well it is placed). Also the share of annotated boxes per class
without a point.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

RANGE_M = 50.0
NEAR_M = 2.0


def annotations(world: Path, split: str, predictions: pd.DataFrame) -> pd.DataFrame:
    """The annotated boxes within 50 m of the predicted samples."""
    frames = []
    for log_id, timestamps in predictions.groupby("log_id")["timestamp_ns"]:
        boxes = pd.read_feather(world / split / str(log_id) / "annotations.feather")
        frames.append(boxes[boxes.timestamp_ns.isin(timestamps.unique())].assign(log_id=log_id))
    boxes = pd.concat(frames)
    return boxes[np.hypot(boxes.tx_m, boxes.ty_m) <= RANGE_M]


def nearest_same_class(box: pd.Series, truth: pd.DataFrame) -> float:
    """Distance in x, y to the nearest box of `truth` of the same class (inf: none)."""
    same = truth[truth.category == box.category]
    return float(np.hypot(same.tx_m - box.tx_m, same.ty_m - box.ty_m).min()) if len(same) else np.inf


def main(predictions_dir: Path, world: Path, split: str) -> None:
    predictions = pd.read_feather(predictions_dir / "detections.feather")
    truth = annotations(world, split, predictions)
    rows = []
    for (log_id, ts), boxes in predictions.groupby(["log_id", "timestamp_ns"]):
        here = truth[(truth.log_id == log_id) & (truth.timestamp_ns == ts)]
        scored, empty = here[here.num_interior_pts > 0], here[here.num_interior_pts == 0]
        for _, box in boxes.iterrows():
            rows.append((box.score, nearest_same_class(box, scored), nearest_same_class(box, empty)))
    ranked = pd.DataFrame(rows, columns=["score", "to_scored", "to_empty"]).sort_values(
        "score", ascending=False
    )
    for top in (500, 1000, 2000, len(ranked)):
        false = ranked.head(top)[lambda f: f.to_scored > NEAR_M]
        share = float((false.to_empty <= NEAR_M).mean()) if len(false) else 0.0
        print(
            f"best {top}: {len(false)} false, {share:.2f} of them within {NEAR_M} m of a box without a point"
        )
    empty_share = truth.groupby("category").num_interior_pts.apply(lambda n: float((n == 0).mean()))
    overall = float((truth.num_interior_pts == 0).mean())
    print(f"annotated boxes without a LiDAR point: {overall:.2f}; per class:", empty_share.round(2).to_dict())


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3] if len(sys.argv) == 4 else "val")
