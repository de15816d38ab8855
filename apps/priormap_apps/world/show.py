"""Pictures of a generated world: a bird's-eye view of map, routes and objects, and a camera mosaic."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from priormap.errors import InvalidArgument, NotFound
from priormap_apps.world.sensors import RING_CAMERAS

if TYPE_CHECKING:
    from priormap.geometry import SE3
    from priormap_apps.world.city import City


def _load_world(world_dir: Path) -> dict[str, Any]:
    path = world_dir / "world.json"
    if not path.is_file():
        raise NotFound("world", f"{world_dir} holds no world.json (not a generated world)")
    desc: dict[str, Any] = json.loads(path.read_text())
    return desc


def _pick_log(desc: dict[str, Any], log: str | None) -> dict[str, Any]:
    logs: list[dict[str, Any]] = desc["logs"]
    if log is None:
        return logs[0]
    if log.isdigit() and int(log) < len(logs):
        return logs[int(log)]
    for entry in logs:
        if entry["log_id"] == log:
            return entry
    raise NotFound("log", f"no log {log!r} in this world (give an index 0..{len(logs) - 1} or a log id)")


def show_world(world_dir: Path, out_png: Path, log: str | None = None, frame: int = 0) -> tuple[Path, Path]:
    """Write the bird's-eye PNG to `out_png` and the camera mosaic beside it (`<stem>_cameras.png`).

    Args:
        world_dir: a directory written by `generate_world`.
        out_png: path of the bird's-eye PNG.
        log: log index or id for the mosaic and the highlighted objects (default: the first log).
        frame: frame index within that log.

    Returns:
        Paths of the two PNGs.
    """
    import matplotlib

    matplotlib.use("Agg")

    desc = _load_world(world_dir)
    entry = _pick_log(desc, log)
    if not 0 <= frame < int(entry["num_frames"]):
        raise InvalidArgument("frame", f"must be in [0, {entry['num_frames']}), got {frame}")
    city = _world_city(desc)
    log_dir = world_dir / entry["split"] / entry["log_id"]
    ts, city_T_ego = _frame_pose(log_dir, frame)
    _birds_eye_png(desc, city, world_dir, log_dir, frame, ts, city_T_ego, out_png)
    cams_png = out_png.with_name(out_png.stem + "_cameras.png")
    _camera_mosaic_png(log_dir, ts, cams_png)
    return out_png, cams_png


def _world_city(desc: dict[str, Any]) -> City:
    """The city of the world's configuration, built again."""
    from priormap_apps.world.city import CityConfig, build_city
    from priormap_apps.world.generate import WorldConfig
    from priormap_apps.world.sensors import LidarModel

    cfg_d = dict(desc["config"])
    cfg = WorldConfig(**{**cfg_d, "city": CityConfig(**cfg_d["city"]), "lidar": LidarModel(**cfg_d["lidar"])})
    return build_city(cfg.city, cfg.seed)


def _frame_pose(log_dir: Path, frame: int) -> tuple[int, SE3]:
    """The timestamp and the ego pose of a log's frame."""
    import pandas as pd

    from priormap.geometry import SE3

    poses = pd.read_feather(log_dir / "city_SE3_egovehicle.feather")
    ts = int(poses["timestamp_ns"].iloc[frame])
    row = poses.iloc[frame]
    city_T_ego = SE3.from_quaternion(row.qw, row.qx, row.qy, row.qz, np.array([row.tx_m, row.ty_m, row.tz_m]))
    return ts, city_T_ego


def _birds_eye_png(
    desc: dict[str, Any],
    city: City,
    world_dir: Path,
    log_dir: Path,
    frame: int,
    ts: int,
    city_T_ego: SE3,
    out_png: Path,
) -> None:
    """The bird's-eye view: ground, buildings, map, changes, every route, the frame's objects and ego."""
    import matplotlib.pyplot as plt

    x0, y0, x1, y1 = city.bounds_m
    fig, ax = plt.subplots(figsize=(10, 10 * (y1 - y0) / (x1 - x0)), dpi=110)
    _draw_ground(ax, city)
    _draw_buildings(ax, city)
    _draw_vector_map(ax, city)
    _draw_changes(ax, desc)
    _draw_routes(ax, world_dir, desc)
    _draw_objects(ax, log_dir, frame, ts, city_T_ego)
    ax.plot([city_T_ego.translation[0]], [city_T_ego.translation[1]], marker="*", ms=14, color="black")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_title(f"{desc['city_long_name']} ({desc['city_name']}), seed {desc['seed']}")
    ax.legend(loc="upper right", fontsize=7)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, bbox_inches="tight")
    plt.close(fig)


def _draw_ground(ax: Any, city: City) -> None:
    """The ground materials, one colour each, at about 0.5 m a pixel."""
    palette = np.array(
        [
            [0.36, 0.55, 0.25],
            [0.35, 0.35, 0.37],
            [0.95, 0.95, 0.95],
            [0.95, 0.8, 0.2],
            [0.85, 0.85, 0.85],
            [0.7, 0.68, 0.64],
        ]
    )
    step = max(1, round(0.5 / city.ground.res_m))
    ground = palette[city.ground.materials[::step, ::step]]
    x0, y0 = city.bounds_m[0], city.bounds_m[1]
    ax.imshow(
        ground,
        origin="lower",
        extent=(
            x0,
            x0 + ground.shape[1] * step * city.ground.res_m,
            y0,
            y0 + ground.shape[0] * step * city.ground.res_m,
        ),
    )


def _draw_buildings(ax: Any, city: City) -> None:
    """The footprints of the buildings, filled with their colour."""
    boxes = city.boxes
    for k in np.flatnonzero(boxes.semantic == 7):  # buildings
        c, h, yaw = boxes.center_m[k], boxes.half_m[k], boxes.yaw_rad[k]
        corners = np.array([[-h[0], -h[1]], [h[0], -h[1]], [h[0], h[1]], [-h[0], h[1]], [-h[0], -h[1]]])
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        pts = corners @ rot.T + c[:2]
        ax.fill(pts[:, 0], pts[:, 1], color=boxes.color[k], alpha=0.9, lw=0.3, ec="k")


def _draw_vector_map(ax: Any, city: City) -> None:
    """The lane boundaries (outside intersections) and the pedestrian crossings."""
    for lane in city.vector_map["lane_segments"].values():
        if lane["is_intersection"]:
            continue
        for side in ("left_lane_boundary", "right_lane_boundary"):
            p = np.array([[q["x"], q["y"]] for q in lane[side]])
            ax.plot(p[:, 0], p[:, 1], color="tab:cyan", lw=0.4, alpha=0.6)
    for pc in city.vector_map["pedestrian_crossings"].values():
        p = np.array([[q["x"], q["y"]] for q in pc["edge1"] + pc["edge2"][::-1] + pc["edge1"][:1]])
        ax.plot(p[:, 0], p[:, 1], color="tab:purple", lw=0.8)


def _draw_changes(ax: Any, desc: dict[str, Any]) -> None:
    """The scheduled changes (`--changes`): outlined, with their id."""
    for change in desc.get("changes", []):
        p = np.array(change["region_xy_m"] + change["region_xy_m"][:1])
        ax.plot(p[:, 0], p[:, 1], color="magenta", lw=1.2)
        ax.annotate(change["change_id"], p[0], color="magenta", fontsize=6)


def _draw_routes(ax: Any, world_dir: Path, desc: dict[str, Any]) -> None:
    """Every log's ego route, a colour each, labelled in the legend."""
    import matplotlib.pyplot as plt
    import pandas as pd

    colors = plt.get_cmap("tab10")
    for i, lg in enumerate(desc["logs"]):
        lp = pd.read_feather(world_dir / lg["split"] / lg["log_id"] / "city_SE3_egovehicle.feather")
        ax.plot(
            lp["tx_m"],
            lp["ty_m"],
            color=colors(i % 10),
            lw=2.0,
            label=f"{i}: {lg['log_id'][:8]} ({lg['split']})",
        )


def _draw_objects(ax: Any, log_dir: Path, frame: int, ts: int, city_T_ego: SE3) -> None:
    """The centres of the log's annotated objects at the frame."""
    import pandas as pd

    ann = pd.read_feather(log_dir / "annotations.feather")
    ann = ann[ann["timestamp_ns"] == ts]
    if len(ann):
        centers = city_T_ego.transform_points(ann[["tx_m", "ty_m", "tz_m"]].to_numpy())
        ax.scatter(centers[:, 0], centers[:, 1], s=6, c="red", label=f"objects at frame {frame}")


def _camera_mosaic_png(log_dir: Path, ts: int, cams_png: Path) -> None:
    """Camera mosaic: images on top, semantic and depth below, in the ring order."""
    import matplotlib.pyplot as plt
    from PIL import Image

    tiles = []
    for cam in RING_CAMERAS:
        img = np.asarray(Image.open(log_dir / "sensors" / "cameras" / cam / f"{ts}.jpg").convert("RGB"))
        sem = np.asarray(Image.open(log_dir / "synthetic" / "semantic" / cam / f"{ts}.png"))
        depth = np.asarray(Image.open(log_dir / "synthetic" / "depth" / cam / f"{ts}.png")).astype(np.float64)
        sem_rgb = (plt.get_cmap("tab20")(sem % 20)[:, :, :3] * 255).astype(np.uint8)
        d = np.where(depth > 0, 1.0 - np.clip(depth / 60000.0, 0, 1), 0.0)
        depth_rgb = (plt.get_cmap("magma")(d)[:, :, :3] * 255).astype(np.uint8)
        tiles.append(np.concatenate([img, sem_rgb, depth_rgb], axis=0))
    height = max(t.shape[0] for t in tiles)
    padded = [np.pad(t, ((0, height - t.shape[0]), (0, 4), (0, 0))) for t in tiles]
    mosaic = np.concatenate(padded, axis=1)
    Image.fromarray(mosaic).save(cams_png)
