"""Which boxes a run puts near the annotated objects of one class, by range.

    .venv/bin/python scripts/near_boxes.py PREDICTIONS WORLD [CLASS] [SPLIT]

PREDICTIONS is a `priormap predict --out`, WORLD its dataset root (CLASS: PEDESTRIAN, SPLIT: val). For
every annotated object of CLASS within 50 m of a predicted sample: whether a box of its class lies within
2 m, the distance to the nearest box of any class (per range bin), and the classes of the boxes within
2 m of any of them.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

BINS_M = ((0, 10), (10, 20), (20, 30), (30, 50))


def main(predictions_dir: Path, world: Path, category: str, split: str) -> None:
    predictions = pd.read_feather(predictions_dir / "detections.feather")
    rows, near_classes = [], Counter()
    for (log_id, ts), boxes in predictions.groupby(["log_id", "timestamp_ns"]):
        truth = pd.read_feather(world / split / str(log_id) / "annotations.feather")
        truth = truth[(truth.timestamp_ns == ts) & (truth.category == category)]
        for _, obj in truth[np.hypot(truth.tx_m, truth.ty_m) <= 50.0].iterrows():
            d = np.hypot(boxes.tx_m - obj.tx_m, boxes.ty_m - obj.ty_m).to_numpy()
            near = boxes[d < 2.0]
            near_classes.update(near.category)
            rows.append(
                (float(np.hypot(obj.tx_m, obj.ty_m)), float(d.min()), bool((near.category == category).any()))
            )
    found = pd.DataFrame(rows, columns=["range_m", "nearest_m", "same_class_2m"])
    print(
        f"{category}: {len(found)} within 50 m, {found.same_class_2m.mean():.3f} with a box of its class "
        "within 2 m"
    )
    for lo, hi in BINS_M:
        part = found[(found.range_m >= lo) & (found.range_m < hi)]
        print(
            f"  {lo}-{hi} m: {len(part)}, same class within 2 m {part.same_class_2m.mean():.2f}, "
            f"nearest box (median) {part.nearest_m.median():.1f} m"
        )
    print("  boxes within 2 m, by class:", dict(near_classes.most_common()))


if __name__ == "__main__":
    if not 3 <= len(sys.argv) <= 5:
        raise SystemExit(__doc__)
    args = sys.argv[1:] + ["PEDESTRIAN", "val"][len(sys.argv) - 3 :]
    main(Path(args[0]), Path(args[1]), args[2], args[3])
