"""Does a run find moving objects as well as standing ones? Per class, by whether the object moves.

    .venv/bin/python scripts/moving_objects.py PREDICTIONS WORLD [SPLIT]

PREDICTIONS is a `priormap predict --out`, WORLD its dataset root (SPLIT: val). An object moves when its
track's centre, in the city frame, travels at 0.3 m/s or more between its first and last annotation.
For the evaluated objects (a LiDAR point inside, within 50 m) of the predicted samples: the share with a
box of their class within 2 m, per class and state, and for cars by range. Then, for every split of
WORLD, the share of moving cars among the cars within 30 m that hold a point: what the training drives
teach against what the held-out drives ask.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

MOVING_MPS = 0.3


def track_speeds(log_dir: Path) -> dict[str, float]:
    """Mean city-frame speed of every track of a log, first to last annotation (0 for a single one)."""
    ann = pd.read_feather(log_dir / "annotations.feather")
    poses = pd.read_feather(log_dir / "city_SE3_egovehicle.feather").set_index("timestamp_ns")
    speeds = {}
    for track, rows in ann.sort_values("timestamp_ns").groupby("track_uuid"):
        if len(rows) < 2:
            speeds[str(track)] = 0.0
            continue
        ends = rows.iloc[[0, -1]]
        pose = poses.loc[ends.timestamp_ns]
        rot = Rotation.from_quat(pose[["qx", "qy", "qz", "qw"]].to_numpy())
        centre_ego = ends[["tx_m", "ty_m", "tz_m"]].to_numpy(copy=True)
        city = rot.apply(centre_ego) + pose[["tx_m", "ty_m", "tz_m"]].to_numpy()
        span_s = (ends.timestamp_ns.iloc[1] - ends.timestamp_ns.iloc[0]) * 1e-9
        speeds[str(track)] = float(np.linalg.norm(city[1, :2] - city[0, :2]) / span_s)
    return speeds


def found_objects(predictions: pd.DataFrame, world: Path, split: str) -> pd.DataFrame:
    """One row per evaluated object of a predicted sample: class, moving, range, found within 2 m."""
    rows = []
    for log_id, boxes_of_log in predictions.groupby("log_id"):
        log_dir = world / split / str(log_id)
        speeds = track_speeds(log_dir)
        ann = pd.read_feather(log_dir / "annotations.feather")
        for ts, boxes in boxes_of_log.groupby("timestamp_ns"):
            truth = ann[(ann.timestamp_ns == ts) & (ann.num_interior_pts > 0)]
            truth = truth[np.hypot(truth.tx_m, truth.ty_m) <= 50.0]
            for obj in truth.itertuples():
                same = boxes[boxes.category == obj.category]
                d = np.hypot(same.tx_m - obj.tx_m, same.ty_m - obj.ty_m)
                moving = speeds[str(obj.track_uuid)] >= MOVING_MPS
                range_m = float(np.hypot(obj.tx_m, obj.ty_m))
                rows.append((obj.category, moving, range_m, bool((d < 2.0).any())))
    return pd.DataFrame(rows, columns=["category", "moving", "range_m", "found_2m"])


def moving_car_share(world: Path) -> None:
    """Per split: moving cars among the cars within 30 m that hold a LiDAR point."""
    for split_dir in sorted(p for p in world.iterdir() if p.is_dir() and not p.name.startswith(".")):
        moving = total = 0
        for log_dir in sorted(p for p in split_dir.iterdir() if (p / "annotations.feather").is_file()):
            speeds = track_speeds(log_dir)
            ann = pd.read_feather(log_dir / "annotations.feather")
            cars = ann[(ann.category == "REGULAR_VEHICLE") & (ann.num_interior_pts > 0)]
            cars = cars[np.hypot(cars.tx_m, cars.ty_m) < 30.0]
            total += len(cars)
            moving += int(sum(speeds[str(t)] >= MOVING_MPS for t in cars.track_uuid))
        if total:
            print(f"{split_dir.name}: {moving} of {total} cars within 30 m move ({moving / total:.1%})")


def main(predictions_dir: Path, world: Path, split: str) -> None:
    found = found_objects(pd.read_feather(predictions_dir / "detections.feather"), world, split)
    table = found.groupby(["category", "moving"]).found_2m.agg(["mean", "size"])
    print("share of evaluated objects with a box of their class within 2 m")
    print(table.rename(columns={"mean": "found", "size": "objects"}).round(3).to_string())
    cars = found[found.category == "REGULAR_VEHICLE"]
    bins = pd.cut(cars.range_m, [0, 10, 20, 30, 50])
    print("\ncars, by range")
    print(cars.groupby(["moving", bins], observed=True).found_2m.agg(["mean", "size"]).round(3).to_string())
    print()
    moving_car_share(world)


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3] if len(sys.argv) == 4 else "val")
