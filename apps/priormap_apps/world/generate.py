# ruff: noqa: N802  # transforms are named dst_T_src (docs/design.md §3)
"""Generation of a synthetic multi-traversal world in the Argoverse 2 sensor-dataset layout."""

from __future__ import annotations

import itertools
import json
import math
import multiprocessing
import shutil
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from priormap.errors import InvalidArgument
from priormap.geometry import SE3, transform_points_f32
from priormap.typing import NDArrayF64, NDArrayI64
from priormap_apps.world import av2io, scene
from priormap_apps.world.agents import (
    Agent,
    EgoTrajectory,
    Node,
    agent_boxes,
    make_agents,
    plan_route,
    trajectory,
)
from priormap_apps.world.change_views import city_views, clear_agents, describe_changes
from priormap_apps.world.changes import WorldChange, plan_changes
from priormap_apps.world.city import City, CityConfig, build_city
from priormap_apps.world.noise import value_noise
from priormap_apps.world.render import ImageCuller, Lighting, classify, raycast, shade, tile_order
from priormap_apps.world.scene import BoxSet
from priormap_apps.world.sensors import (
    LIDAR_NAME,
    CameraModel,
    LidarModel,
    build_rig,
    extrinsic,
    landscape_height_px,
)

GENERATOR_VERSION = "1.2.0"
"""1.1: a held-out drive drives again a train drive's streets (1.0 could start where no train drive ran).
1.2: a dated change (`--changes`) keeps two near drives on each side of its date where the drives allow
(1.1 could leave one after it); a world without changes is as in 1.1."""
CITY_CODE = "SYN"
CITY_LONG_NAME = "Synthetic Grid City"
DEPTH_MAX_M = 65.535
CAMERA_MAX_RANGE_M = 150.0
ANNOTATION_RANGE_M = 100.0
BASE_TIME_NS = 1_700_000_000 * 10**9  # 2023-11-14, an arbitrary fixed epoch for the first log
_UUID_NAMESPACE = uuid.UUID("6f1c2a4e-3b1d-4e8a-9a57-2c7d1f0e9b31")

# LiDAR intensity per semantic class (paint, signs and construction cones are retro-reflective).
_INTENSITY = np.array(
    [0, 18, 180, 150, 35, 45, 25, 40, 70, 240, 90, 30, 60, 60, 30, 40, 200, 45], dtype=np.float64
)


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a generated world; the same config gives byte-identical output.

    Attributes:
        seed: world seed.
        num_logs: number of traversals.
        num_frames: frames per traversal (at `frame_rate_hz`).
        width_px: width of the landscape ring cameras.
        height_px: their height; 0 takes AV2's aspect ratio.
        val_logs: the last `val_logs` logs go to split `val`, the others to `train`.
        frame_rate_hz: rate of the synchronized frames (cameras and LiDAR share each timestamp).
        density: multiplier of the number of dynamic objects.
        speed_mps: ego cruising speed.
        jpeg_quality: JPEG quality of the camera images.
        city: street-grid parameters.
        lidar: LiDAR pattern.
        changes: schedule changes of the city between logs (`changes.plan_changes`), listed in world.json.
    """

    seed: int = 0
    num_logs: int = 4
    num_frames: int = 150
    width_px: int = 320
    height_px: int = 0
    val_logs: int = 0
    frame_rate_hz: float = 10.0
    density: float = 1.0
    speed_mps: float = 8.0
    jpeg_quality: int = 90
    city: CityConfig = field(default_factory=CityConfig)
    lidar: LidarModel = field(default_factory=LidarModel)
    changes: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.seed < 2**63:
            raise InvalidArgument("seed", f"must be in [0, 2^63), got {self.seed}")
        if not 1 <= self.num_logs <= 1000:
            raise InvalidArgument("logs", f"must be in [1, 1000], got {self.num_logs}")
        if not 1 <= self.num_frames <= 100_000:
            raise InvalidArgument("frames", f"must be in [1, 100000], got {self.num_frames}")
        if not 16 <= self.width_px <= 4096:
            raise InvalidArgument("width", f"must be in [16, 4096], got {self.width_px}")
        if self.height_px != 0 and not 16 <= self.height_px <= 4096:
            raise InvalidArgument("height", f"must be 0 (AV2 aspect) or in [16, 4096], got {self.height_px}")
        if not 0 <= self.val_logs <= self.num_logs:
            raise InvalidArgument("val_logs", f"must be in [0, logs={self.num_logs}], got {self.val_logs}")
        if not 0.5 <= self.frame_rate_hz <= 20.0:
            raise InvalidArgument("frame_rate_hz", f"must be in [0.5, 20], got {self.frame_rate_hz}")
        if not 0.0 <= self.density <= 5.0:
            raise InvalidArgument("density", f"must be in [0, 5], got {self.density}")
        if not 1.0 <= self.speed_mps <= 20.0:
            raise InvalidArgument("speed_mps", f"must be in [1, 20], got {self.speed_mps}")
        if not 10 <= self.jpeg_quality <= 100:
            raise InvalidArgument("jpeg_quality", f"must be in [10, 100], got {self.jpeg_quality}")

    @property
    def image_height_px(self) -> int:
        """Height of the landscape cameras."""
        return self.height_px or landscape_height_px(self.width_px)

    @property
    def frame_period_ns(self) -> int:
        """Nanoseconds between frames."""
        return round(1e9 / self.frame_rate_hz)


@dataclass(frozen=True, eq=False)
class LogPlan:
    """One traversal: who, when, where, and with which dynamic objects.

    Attributes:
        index: position among the world's logs.
        log_id: AV2-style UUID.
        split: `train` or `val`.
        timestamps_ns: (F,) frame timestamps.
        ego: ego trajectory at those frames.
        agents: dynamic objects.
        lighting: time-of-day illumination.
    """

    index: int
    log_id: str
    split: str
    timestamps_ns: NDArrayI64
    ego: EgoTrajectory
    agents: tuple[Agent, ...]
    lighting: Lighting

    def city_T_ego(self, frame: int) -> SE3:
        """Ego pose at `frame`."""
        x, y = self.ego.xy_m[frame]
        return SE3.from_yaw(float(self.ego.yaw_rad[frame]), np.array([x, y, 0.0]))


def _lighting(rng: np.random.Generator, start_ns: int) -> Lighting:
    hour = 7.0 + ((start_ns / 3.6e12) % 11.0)  # daylight 07:00 .. 18:00
    day = (hour - 7.0) / 11.0
    elevation = math.radians(15.0 + 50.0 * math.sin(math.pi * day))
    azimuth = math.radians(90.0 + 180.0 * day) + float(rng.uniform(-0.2, 0.2))
    sun = (
        math.cos(elevation) * math.cos(azimuth),
        math.cos(elevation) * math.sin(azimuth),
        math.sin(elevation),
    )
    warm = 1.0 - math.sin(math.pi * day)
    tint = (1.0 + 0.08 * warm, 1.0, 1.0 - 0.12 * warm)
    return Lighting(sun, float(rng.uniform(0.5, 0.75)), float(rng.uniform(0.38, 0.5)), tint)


def plan_logs(city: City, cfg: WorldConfig) -> list[LogPlan]:
    """Plan every traversal; each log after the first starts on a street an earlier log drove.

    A held-out (`val`) log drives again the streets of a train log, from where that log started: the prior
    map, built from the train logs, covers it as it covers a fleet vehicle on its daily route (lanes,
    speed, traffic and light differ). Train logs draw exactly as before.

    Args:
        city: the city.
        cfg: world config.

    Returns:
        The logs, in time order (hours to days apart).
    """
    plans: list[LogPlan] = []
    dt_s = 1.0 / cfg.frame_rate_hz
    start_ns = BASE_TIME_NS
    for i in range(cfg.num_logs):
        rng = np.random.default_rng([cfg.seed, 2, i])
        if i > 0:
            start_ns += int(rng.uniform(3.0, 40.0) * 3600) * 10**9  # 3 h .. 40 h after the previous log
        split = "val" if i >= cfg.num_logs - cfg.val_logs else "train"
        known: frozenset[frozenset[Node]] = frozenset()
        train = [p for p in plans if p.split == "train"]
        if split == "val" and train:
            segments = _driven_segments(city, train[int(rng.integers(len(train)))])
            known = frozenset(frozenset(pair) for pair in segments)
            first = segments[0]
        elif plans:
            prev = plans[int(rng.integers(len(plans)))].ego.nodes
            k = int(rng.integers(len(prev) - 1))
            first = (prev[k], prev[k + 1]) if rng.random() < 0.5 else (prev[k + 1], prev[k])
        else:
            a = (int(rng.integers(len(city.x_streets))), int(rng.integers(len(city.y_streets))))
            nbs = [(a[0] + d0, a[1] + d1) for d0, d1 in ((1, 0), (-1, 0), (0, 1), (0, -1))]
            nbs = [n for n in nbs if 0 <= n[0] < len(city.x_streets) and 0 <= n[1] < len(city.y_streets)]
            first = (a, nbs[int(rng.integers(len(nbs)))])
        speed = cfg.speed_mps * float(rng.uniform(0.85, 1.15))
        length = speed * cfg.num_frames * dt_s + 80.0
        nodes = plan_route(city, rng, first, length, known)
        ego = trajectory(city, nodes, rng, cfg.num_frames, dt_s, speed)
        agents = make_agents(city, ego, rng, dt_s, cfg.density)
        log_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
        ts = start_ns + np.arange(cfg.num_frames, dtype=np.int64) * cfg.frame_period_ns
        plans.append(LogPlan(i, log_id, split, ts, ego, tuple(agents), _lighting(rng, start_ns)))
    return plans


def _driven_segments(city: City, plan: LogPlan) -> list[tuple[Node, Node]]:
    """The segments of a log's route (pairs of crossings, in order) its ego reaches during the log."""
    driven_m = float(np.linalg.norm(np.diff(plan.ego.xy_m, axis=0), axis=1).sum())
    segments, start_m = [], 0.0
    for a, b in itertools.pairwise(plan.ego.nodes):
        if start_m > driven_m:
            break
        segments.append((a, b))
        start_m += float(np.linalg.norm(city.node_xy(*b) - city.node_xy(*a)))
    return segments


def plan_world(city: City, cfg: WorldConfig) -> tuple[list[LogPlan], tuple[WorldChange, ...]]:
    """Every log and, with `cfg.changes`, the scheduled changes (the agents they displace removed)."""
    plans = plan_logs(city, cfg)
    if not cfg.changes:
        return plans, ()
    changes = plan_changes(city, plans, cfg)
    return [clear_agents(p, changes) for p in plans], changes


def logs_sharing_streets(cfg: WorldConfig, target: int, count: int) -> list[int]:
    """The `count` train logs whose routes share the most street segments with log `target`.

    Ties go to the earlier log. Only planning runs (no rendering), so this is cheap.

    Raises:
        InvalidArgument: `target` is not a log index or `count` < 1.
    """
    if not 0 <= target < cfg.num_logs or count < 1:
        raise InvalidArgument("target", f"need a log index in [0, {cfg.num_logs}) and count >= 1")
    plans = plan_logs(build_city(cfg.city, cfg.seed), cfg)

    def segments(plan: LogPlan) -> set[frozenset[tuple[int, int]]]:
        nodes = plan.ego.nodes
        return {frozenset(pair) for pair in itertools.pairwise(nodes)}

    wanted = segments(plans[target])
    shared = [
        (len(wanted & segments(p)), -p.index) for p in plans if p.split == "train" and p.index != target
    ]
    return [-i for n, i in sorted(shared, reverse=True)[:count] if n > 0]


def track_uuid(log_id: str, key: str) -> str:
    """Track id of object `key` in a log (stable over the log's frames)."""
    return str(uuid.uuid5(_UUID_NAMESPACE, f"{log_id}/{key}"))


@dataclass(frozen=True, eq=False)
class _Context:
    cfg: WorldConfig
    cities: tuple[City, ...]  # the city as each plan's log sees it
    plans: tuple[LogPlan, ...]
    rig: tuple[CameraModel, ...]
    out_dir: Path


_CTX: _Context | None = None


def _set_context(ctx: _Context) -> None:
    global _CTX  # noqa: PLW0603  # per-process worker state, set once by the pool initializer
    _CTX = ctx


def _frame_boxes(city: City, plan: LogPlan, frame: int, center_xy: NDArrayF64) -> BoxSet:
    time_s = float(plan.timestamps_ns[frame] - plan.timestamps_ns[0]) * 1e-9
    dyn = agent_boxes(list(plan.agents), time_s)
    boxes = BoxSet.concat([city.boxes, dyn])
    d = np.linalg.norm(boxes.center_m[:, :2] - center_xy, axis=1) - np.linalg.norm(boxes.half_m, axis=1)
    return boxes.select(d < CAMERA_MAX_RANGE_M)


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera's rendering of a frame.

    Attributes:
        rgb: (H, W, 3) uint8 image.
        depth_m: (H, W) depth along the optical axis, inf where no surface.
        semantic: (H, W) uint8 class ids.
    """

    rgb: np.ndarray
    depth_m: NDArrayF64
    semantic: np.ndarray


def render_camera(
    cam: CameraModel, city_T_ego: SE3, boxes: BoxSet, city: City, lighting: Lighting, seed: int
) -> CameraFrame:
    """Render one camera of the rig.

    Args:
        cam: the camera.
        city_T_ego: ego pose.
        boxes: boxes near the ego.
        city: the city (ground raster).
        lighting: illumination.
        seed: world seed (ground textures).

    Returns:
        Image, depth and semantic classes.
    """
    city_T_cam = city_T_ego @ cam.ego_T_cam
    hw = (cam.intrinsics.height_px, cam.intrinsics.width_px)
    order = tile_order(*hw)
    # einsum, not `@`: BLAS threads would spin on the other core and stall the parallel workers.
    dirs = np.einsum("nc,dc->nd", cam.ray_directions(), city_T_cam.rotation)[order]
    culler = ImageCuller(city_T_cam.rotation.T, city_T_cam.translation, cam.intrinsics)
    hits = raycast(city_T_cam.translation, dirs, boxes, CAMERA_MAX_RANGE_M, image=culler)
    rgb, sem = shade(hits, dirs, boxes, city.ground, lighting, seed)
    out_rgb = np.empty_like(rgb)
    out_rgb[order] = rgb
    out_sem = np.empty_like(sem)
    out_sem[order] = sem
    depth = np.empty(hits.t.shape)
    depth[order] = hits.t
    return CameraFrame(out_rgb.reshape(*hw, 3), depth.reshape(hw), out_sem.reshape(hw))


def render_lidar(
    lidar: LidarModel, city_T_ego: SE3, boxes: BoxSet, city: City, seed: int
) -> tuple[NDArrayF64, np.ndarray, np.ndarray]:
    """Ray-cast one sweep; returns ego-frame points (N, 3), intensity and laser number (uint8)."""
    ego_T_lidar = extrinsic(LIDAR_NAME)
    city_T_lidar = city_T_ego @ ego_T_lidar
    dirs_lidar, laser = lidar.ray_directions()
    dirs = np.einsum("nc,dc->nd", dirs_lidar, city_T_lidar.rotation)
    hits = raycast(city_T_lidar.translation, dirs, boxes, lidar.max_range_m, group=32)
    keep = np.isfinite(hits.t) & (hits.t >= lidar.min_range_m) & (hits.t <= lidar.max_range_m)
    sem = classify(hits, boxes, city.ground)
    pts_lidar = dirs_lidar[keep] * hits.t[keep, None]
    xyz_ego = transform_points_f32(ego_T_lidar, pts_lidar.astype(np.float32)).astype(np.float64)
    jitter = value_noise(np.arange(keep.sum()) * 0.37, hits.t[keep] * 3.0, seed + 99) - 0.5
    intensity = np.clip(_INTENSITY[sem[keep]] * (1.0 + 0.3 * jitter), 0, 255).astype(np.uint8)
    return xyz_ego, intensity, laser[keep]


def _annotations(plan: LogPlan, city: City, frame: int, xyz_ego: NDArrayF64) -> list[av2io.CuboidRow]:
    city_T_ego = plan.city_T_ego(frame)
    ego_T_city = city_T_ego.inverse()
    time_s = float(plan.timestamps_ns[frame] - plan.timestamps_ns[0]) * 1e-9
    keys, cats, sizes, centers, yaws = [], [], [], [], []
    for ag in plan.agents:
        ((x, y),) = ag.positions(np.array([time_s]))
        keys.append(ag.key)
        cats.append(ag.category)
        sizes.append(ag.size_m)
        centers.append((x, y, ag.size_m[2] / 2))
        yaws.append(ag.heading_rad)
    for so in city.static_objects:
        keys.append(so.key)
        cats.append(so.category)
        sizes.append(so.size_m)
        centers.append(so.center_m)
        yaws.append(so.yaw_rad)
    if not keys:
        return []
    centers_city = np.array(centers, dtype=np.float64)
    near = np.linalg.norm(centers_city[:, :2] - city_T_ego.translation[:2], axis=1) <= ANNOTATION_RANGE_M
    idx = np.flatnonzero(near)
    if idx.size == 0:
        return []
    centers_ego = ego_T_city.transform_points(centers_city[idx])
    size_arr = np.array(sizes, dtype=np.float64)[idx]
    yaw_ego = np.angle(np.exp(1j * (np.array(yaws)[idx] - city_T_ego.yaw_rad)))
    counts = np.zeros(idx.size, dtype=np.int64)
    if xyz_ego.shape[0]:
        tree = cKDTree(xyz_ego)
        radius = np.linalg.norm(size_arr, axis=1) / 2
        for k, cand in enumerate(tree.query_ball_point(centers_ego, radius)):
            if not cand:
                continue
            rel = xyz_ego[cand] - centers_ego[k]
            c, s = math.cos(yaw_ego[k]), math.sin(yaw_ego[k])
            lx = c * rel[:, 0] + s * rel[:, 1]
            ly = -s * rel[:, 0] + c * rel[:, 1]
            half = size_arr[k] / 2
            inside = (np.abs(lx) <= half[0]) & (np.abs(ly) <= half[1]) & (np.abs(rel[:, 2]) <= half[2])
            counts[k] = int(inside.sum())
    ts = int(plan.timestamps_ns[frame])
    return [
        av2io.CuboidRow(
            ts,
            track_uuid(plan.log_id, keys[i]),
            cats[i],
            float(size_arr[k, 0]),
            float(size_arr[k, 1]),
            float(size_arr[k, 2]),
            float(yaw_ego[k]),
            float(centers_ego[k, 0]),
            float(centers_ego[k, 1]),
            float(centers_ego[k, 2]),
            int(counts[k]),
        )
        for k, i in enumerate(idx)
    ]


def log_dir(out_dir: Path, plan: LogPlan) -> Path:
    """`<out>/<split>/<log_id>`."""
    return out_dir / plan.split / plan.log_id


def _render_frame(task: tuple[int, int]) -> tuple[int, int, list[av2io.CuboidRow]]:
    """Render and write every sensor of one frame; returns its annotation rows."""
    assert _CTX is not None, "worker context not initialised"
    ctx = _CTX
    li, frame = task
    plan, city = ctx.plans[li], ctx.cities[li]
    ldir = log_dir(ctx.out_dir, plan)
    ts = int(plan.timestamps_ns[frame])
    city_T_ego = plan.city_T_ego(frame)
    boxes = _frame_boxes(city, plan, frame, city_T_ego.translation[:2])
    for cam in ctx.rig:
        cf = render_camera(cam, city_T_ego, boxes, city, plan.lighting, ctx.cfg.seed)
        depth_mm = np.where(
            np.isfinite(cf.depth_m) & (cf.depth_m < DEPTH_MAX_M), np.round(cf.depth_m * 1000.0), 0
        )
        _imwrite(
            ldir / "sensors" / "cameras" / cam.name / f"{ts}.jpg",
            cf.rgb[:, :, ::-1],
            [cv2.IMWRITE_JPEG_QUALITY, ctx.cfg.jpeg_quality],
        )
        _imwrite(
            ldir / "synthetic" / "depth" / cam.name / f"{ts}.png",
            depth_mm.astype(np.uint16),
            [cv2.IMWRITE_PNG_COMPRESSION, 3],
        )
        _imwrite(
            ldir / "synthetic" / "semantic" / cam.name / f"{ts}.png",
            cf.semantic,
            [cv2.IMWRITE_PNG_COMPRESSION, 3],
        )
    xyz, intensity, laser = render_lidar(ctx.cfg.lidar, city_T_ego, boxes, city, ctx.cfg.seed)
    av2io.write_sweep(ldir / "sensors" / "lidar" / f"{ts}.feather", xyz, intensity, laser)
    return li, frame, _annotations(plan, city, frame, xyz)


def _imwrite(path: Path, image: np.ndarray, params: list[int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image, params):
        raise OSError(f"could not write {path}")


def world_description(
    cfg: WorldConfig, city: City, plans: list[LogPlan], changes: Sequence[WorldChange] = ()
) -> dict[str, Any]:
    """Content of `world.json`; without `cfg.changes`, no `changes` list and no change classes."""
    classes = {**scene.CLASS_NAMES, **(scene.CHANGE_CLASS_NAMES if cfg.changes else {})}
    config = asdict(cfg)
    if not cfg.changes:
        del config["changes"]  # the world.json of a world without changes stays as it was
    desc = {
        "generator": "priormap_apps.world",
        "generator_version": GENERATOR_VERSION,
        "seed": cfg.seed,
        "city_name": CITY_CODE,
        "city_long_name": CITY_LONG_NAME,
        "city_bounds_m": list(city.bounds_m),
        "classes": {str(k): v for k, v in classes.items()},
        "cameras": {"landscape_width_px": cfg.width_px, "landscape_height_px": cfg.image_height_px},
        "frame_rate_hz": cfg.frame_rate_hz,
        "depth_png": {
            "dtype": "uint16",
            "unit": "mm",
            "along": "optical axis",
            "invalid": 0,
            "max_m": DEPTH_MAX_M,
        },
        "semantic_png": {"dtype": "uint8", "table": "classes"},
        "config": config,
        "logs": [
            {
                "log_id": p.log_id,
                "split": p.split,
                "start_timestamp_ns": int(p.timestamps_ns[0]),
                "end_timestamp_ns": int(p.timestamps_ns[-1]),
                "num_frames": int(p.timestamps_ns.size),
                "route_nodes": [list(n) for n in p.ego.nodes],
            }
            for p in plans
        ],
    }
    if cfg.changes:
        desc["changes"] = describe_changes(changes, plans)
    return desc


def generate_world(
    cfg: WorldConfig,
    out_dir: Path,
    workers: int = 1,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    only_logs: Sequence[int] | None = None,
) -> dict[str, Any]:
    """Write the whole world to `out_dir` (AV2 layout plus `synthetic/` extras and `world.json`).

    Args:
        cfg: world config.
        out_dir: output directory; must be absent or empty unless `overwrite`.
        workers: processes rendering frames in parallel (the output does not depend on it).
        overwrite: delete an existing non-empty `out_dir` first.
        progress: called with the number of frames just finished.
        only_logs: write only these log indices (None: all). Every log is still planned, so each one
            written is byte for byte the log of the whole world (a held-out log stays held out).

    Returns:
        The `world.json` content (its `logs` list the written logs).
    """
    if workers < 1 or workers > 64:
        raise InvalidArgument("workers", f"must be in [1, 64], got {workers}")
    if only_logs is not None and (
        not only_logs
        or len(set(only_logs)) != len(only_logs)
        or not all(0 <= i < cfg.num_logs for i in only_logs)
    ):
        raise InvalidArgument(
            "only_logs", f"need distinct log indices in [0, {cfg.num_logs}), got {only_logs}"
        )
    if out_dir.exists() and not out_dir.is_dir():
        raise InvalidArgument("out", f"{out_dir} exists and is not a directory")
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise InvalidArgument("out", f"{out_dir} is not empty (pass --overwrite to replace it)")
        if not (out_dir / "world.json").exists():
            raise InvalidArgument(
                "out", f"{out_dir} is not empty and holds no world.json; refusing to delete it"
            )
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    city = build_city(cfg.city, cfg.seed)
    plans, changes = plan_world(city, cfg)
    cities = city_views(city, changes, plans)
    if only_logs is not None:
        plans = [plans[i] for i in sorted(only_logs)]
        cities = [cities[i] for i in sorted(only_logs)]
    rig = build_rig(cfg.width_px, cfg.image_height_px)
    for plan, view in zip(plans, cities, strict=True):
        ldir = log_dir(out_dir, plan)
        av2io.write_calibration(ldir, rig)
        av2io.write_poses(ldir, plan.timestamps_ns, [plan.city_T_ego(k) for k in range(cfg.num_frames)])
        av2io.write_map(ldir, plan.log_id, CITY_CODE, cfg.seed % 100_000, view.vector_map, city.bounds_m)
    ctx = _Context(cfg, tuple(cities), tuple(plans), rig, out_dir)
    tasks = [(li, k) for li in range(len(plans)) for k in range(cfg.num_frames)]
    rows: dict[tuple[int, int], list[av2io.CuboidRow]] = {}
    if workers == 1:
        _set_context(ctx)
        for task in tasks:
            li, k, r = _render_frame(task)
            rows[(li, k)] = r
            if progress:
                progress(1)
    else:
        mp = multiprocessing.get_context("fork")
        with mp.Pool(workers, initializer=_set_context, initargs=(ctx,)) as pool:
            for li, k, r in pool.imap_unordered(_render_frame, tasks, chunksize=2):
                rows[(li, k)] = r
                if progress:
                    progress(1)
    for li, plan in enumerate(plans):
        log_rows = [row for k in range(cfg.num_frames) for row in rows[(li, k)]]
        av2io.write_annotations(log_dir(out_dir, plan), log_rows)
    desc = world_description(cfg, city, plans, changes)
    desc["written_logs"] = sorted(only_logs) if only_logs is not None else list(range(cfg.num_logs))
    (out_dir / "world.json").write_text(json.dumps(desc, indent=2, sort_keys=True) + "\n")
    return desc
