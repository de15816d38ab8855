"""Localisation probe: does the box head learn to place boxes from what the cameras see?

Training frames are generated on the fly and never repeat: a level ring of cameras, cars at random places
around the ego, and images that are black except for a white silhouette (the projected rectangle of each
box's corners) where a car is. Memorising anchors cannot help here; only the image path
(backbone -> key points projected into the cameras -> deformable sampling -> refinement) can. After training,
held-out frames measure, per encoded box dimension, how far the denoising queries' boxes are from their
targets before refinement (the injected noise) and after each decoder layer. A dimension the anchor
embedding alone can fix (height, size, velocity: constant here) should shrink; x and y shrink only if the
image path localises. The x-y error is also split along the ego's line of sight to the car (radial, which
a single image shows only through size and ground contact) and across it (tangential, which shifts the
silhouette sideways and is the first thing an image path learns). The recall of the normal queries'
decoded boxes is reported beside it.

Notation:
    B: batch size; N: cameras; M: boxes per frame; L: decoder layers.
"""

# Frame names follow the project convention `dst_T_src` (docs/design.md §3), which pep8-naming flags.

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from priormap.data.dataset import DETECTION_CLASSES, Batch
from priormap.errors import InvalidArgument
from priormap_perception.model.config import ModelConfig
from priormap_perception.model.decode import decode_detections
from priormap_perception.model.denoising import make_denoising
from priormap_perception.model.losses import Targets
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.model.perspective import box_corners
from priormap_perception.train.loop import TrainConfig, Trainer

BOX_DIM_NAMES = ("x", "y", "z", "log_w", "log_l", "log_h", "sin", "cos", "vx", "vy")
COLUMNS = (*BOX_DIM_NAMES, "radial", "tangential")
CAR_LWH_M = (4.5, 1.9, 1.6)
CAMERA_HEIGHT_M = 1.6
VEHICLE = DETECTION_CLASSES.index("REGULAR_VEHICLE")


@dataclass(frozen=True)
class ProbeConfig:
    """What the probe trains on and how long.

    Attributes:
        steps: training steps, one fresh batch each.
        batch_size: frames per step.
        boxes_per_frame: cars per frame.
        radius_m: (min, max) distance of the cars from the ego.
        lr: peak learning rate.
        eval_frames: held-out frames scored after training.
        seed: seed of the model, the frames and the noise.
    """

    steps: int = 400
    batch_size: int = 2
    boxes_per_frame: int = 6
    radius_m: tuple[float, float] = (6.0, 26.0)
    lr: float = 2e-3
    eval_frames: int = 8
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps <= 0 or self.batch_size <= 0 or self.boxes_per_frame <= 0 or self.eval_frames <= 0:
            raise InvalidArgument("probe", "steps, batch size, boxes per frame and eval frames must be > 0")
        if not 0 < self.radius_m[0] < self.radius_m[1]:
            raise InvalidArgument("radius_m", f"needs 0 < min < max, got {self.radius_m}")


@dataclass(frozen=True)
class ProbeReport:
    """What the probe measured on held-out frames.

    Attributes:
        noise_error: mean |denoising anchor - target| per `COLUMNS` entry (before any layer): the 10
            encoded dimensions, then the radial and tangential parts of the x-y error.
        layer_errors: the same after each decoder layer, one tuple per layer.
        recall: "score>=T, within D m" -> fraction of cars with a decoded box that close.
        steps: training steps run.
        seconds: wall time of training and scoring.
    """

    noise_error: tuple[float, ...]
    layer_errors: tuple[tuple[float, ...], ...]
    recall: dict[str, float] = field(default_factory=dict)
    steps: int = 0
    seconds: float = 0.0

    def reduction(self, dim: str) -> float:
        """1 - (last layer error / noise) of one dimension: 0 means nothing learned, 1 means perfect."""
        i = COLUMNS.index(dim)
        return 1.0 - self.layer_errors[-1][i] / max(self.noise_error[i], 1e-9)

    def to_markdown(self) -> str:
        """The residual table and the recall lines."""
        head = "| | " + " | ".join(COLUMNS) + " |"
        rows = [head, "|" + " --- |" * (len(COLUMNS) + 1)]
        rows.append("| noise | " + " | ".join(f"{v:.3f}" for v in self.noise_error) + " |")
        for i, errors in enumerate(self.layer_errors):
            rows.append(f"| layer {i} | " + " | ".join(f"{v:.3f}" for v in errors) + " |")
        rows.append("")
        rows += [f"- {k}: {v:.2f}" for k, v in self.recall.items()]
        return "\n".join(rows)


SUMMARY_DIMS = ("x", "y", "radial", "tangential")


def summary_markdown(reports: dict[int, ProbeReport]) -> str:
    """One row per seed and a mean row: the reduction of the x-y errors and the recall at score >= 0.

    The probe's outcome after a few hundred steps varies a lot between seeds (whether the image path has
    started to localise yet), so a setting is compared over several seeds, not on one.
    """
    recall_keys = ("score>=0, within 1 m", "score>=0, within 2 m")
    head = "| seed | " + " | ".join(f"{d} reduction" for d in SUMMARY_DIMS) + " | " + " | ".join(recall_keys)
    rows = [head + " |", "|" + " --- |" * (1 + len(SUMMARY_DIMS) + len(recall_keys))]
    table = {
        seed: [r.reduction(d) for d in SUMMARY_DIMS] + [r.recall.get(k, math.nan) for k in recall_keys]
        for seed, r in reports.items()
    }
    for seed, values in table.items():
        rows.append(f"| {seed} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
    if len(table) > 1:
        means = [sum(col) / len(col) for col in zip(*table.values(), strict=True)]
        rows.append("| mean | " + " | ".join(f"{v:.2f}" for v in means) + " |")
    return "\n".join(rows)


def ring_rig(
    num_cameras: int, image_hw: tuple[int, int], height_m: float = CAMERA_HEIGHT_M
) -> tuple[Tensor, Tensor]:
    """(N, 3, 3) intrinsics and (N, 4, 4) ego_T_cam of level cameras spread evenly in yaw (90 deg wide)."""
    h, w = image_hw
    f = w / 2.0
    k = torch.tensor([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    ego_R_optical = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    poses = torch.eye(4).repeat(num_cameras, 1, 1)
    for n in range(num_cameras):
        a = 2 * math.pi * n / num_cameras
        c, s = math.cos(a), math.sin(a)
        poses[n, :3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ ego_R_optical
        poses[n, 2, 3] = height_m
    return k.expand(num_cameras, 3, 3).clone(), poses


def paint(
    centre: Tensor,
    size_lwh: Tensor,
    yaw: Tensor,
    intrinsics: Tensor,
    ego_T_cam: Tensor,
    image_hw: tuple[int, int],
) -> tuple[Tensor, Tensor]:
    """White silhouettes of the boxes and a depth map: (N, 3, H, W) uint8 and (N, H, W) float32.

    Each box fills the rectangle spanned by its projected corners (boxes with a corner behind the camera are
    skipped), nearer boxes over farther ones. Depth is a flat ground every other row below the horizon,
    and each silhouette's centre depth on it.
    """
    h, w = image_hw
    n = intrinsics.shape[0]
    images = torch.zeros(n, 3, h, w, dtype=torch.uint8)
    depth = torch.zeros(n, h, w)
    f = float(intrinsics[0, 1, 1])
    for v in range(h // 2 + 1, h, 2):
        depth[:, v, :] = CAMERA_HEIGHT_M * f / (v + 0.5 - h / 2.0)
    corners = box_corners(centre, size_lwh, yaw)  # (M, 8, 3)
    homo = torch.cat([corners, torch.ones(*corners.shape[:2], 1)], dim=-1)  # (M, 8, 4)
    cam_T_ego = torch.linalg.inv(ego_T_cam)  # (N, 4, 4)
    for cam in range(n):
        in_cam = homo @ cam_T_ego[cam].T  # (M, 8, 4)
        z = in_cam[..., 2]
        order = z.mean(dim=1).argsort(descending=True)  # far to near, so near boxes paint last
        for m in order.tolist():
            if bool((z[m] <= 0.1).any()):
                continue
            pix = in_cam[m, :, :3] @ intrinsics[cam].T  # (8, 3)
            uv = pix[:, :2] / pix[:, 2:3]
            u0, u1 = (int(uv[:, 0].min().clamp(0, w)), int(uv[:, 0].max().ceil().clamp(0, w)))
            v0, v1 = (int(uv[:, 1].min().clamp(0, h)), int(uv[:, 1].max().ceil().clamp(0, h)))
            if u1 <= u0 or v1 <= v0:
                continue
            images[cam, :, v0:v1, u0:u1] = 255
            depth[cam, v0:v1, u0:u1] = float(z[m].mean())
    return images, depth


def probe_batch(config: ModelConfig, probe: ProbeConfig, generator: torch.Generator, t_ns: int) -> Batch:
    """One batch of fresh probe frames for `config`'s cameras and image size."""
    b, m = probe.batch_size, probe.boxes_per_frame
    intrinsics, ego_T_cam = ring_rig(config.num_cameras, config.image_hw)
    lo, hi = probe.radius_m
    angle = torch.rand(b, m, generator=generator) * 2 * math.pi
    radius = lo + torch.rand(b, m, generator=generator) * (hi - lo)
    centre = torch.stack(
        [radius * angle.cos(), radius * angle.sin(), torch.full_like(radius, CAR_LWH_M[2] / 2)], dim=-1
    )  # (B, M, 3)
    size = torch.tensor(CAR_LWH_M).expand(b, m, 3).clone()
    yaw = (torch.rand(b, m, generator=generator) * 2 - 1) * math.pi
    painted = [paint(centre[i], size[i], yaw[i], intrinsics, ego_T_cam, config.image_hw) for i in range(b)]
    k = config.mapping.num_points
    return Batch(
        images=torch.stack([p[0] for p in painted]),
        intrinsics=intrinsics.expand(b, -1, -1, -1).clone(),
        ego_T_cam=ego_T_cam.expand(b, -1, -1, -1).clone(),
        aug_T_ego=torch.eye(4).repeat(b, 1, 1),
        city_T_ego=torch.eye(4, dtype=torch.float64).repeat(b, 1, 1),
        timestamps_ns=torch.full((b,), t_ns, dtype=torch.int64),
        log_ids=tuple(f"probe-{i}" for i in range(b)),
        depth=torch.stack([p[1] for p in painted]),
        box_center_m=centre,
        box_size_lwh_m=size,
        box_yaw_rad=yaw,
        box_velocity_mps=torch.zeros(b, m, 3),
        box_labels=torch.full((b, m), VEHICLE, dtype=torch.long),
        box_track_ids=torch.arange(m).expand(b, m).clone(),
        box_mask=torch.ones(b, m, dtype=torch.bool),
        polylines_m=torch.zeros(b, 1, k, 2),
        polyline_labels=torch.full((b, 1), -1, dtype=torch.long),
        polyline_mask=torch.zeros(b, 1, dtype=torch.bool),
        prior_points=None,
        prior_mask=None,
    )


def _errors(boxes: Tensor, target: Tensor) -> Tensor:
    """(K, >=10) boxes against (K, 10) targets -> (K, 12) |errors|: the 10 dims, radial, tangential."""
    error = boxes[:, :10] - target
    sight = target[:, :2] / target[:, :2].norm(dim=-1, keepdim=True).clamp(min=1e-6)  # (K, 2) ego -> car
    radial = (error[:, :2] * sight).sum(dim=-1)
    tangential = error[:, 0] * sight[:, 1] - error[:, 1] * sight[:, 0]
    return torch.cat([error, radial[:, None], tangential[:, None]], dim=-1).abs()


@torch.no_grad()
def score(model: PerceptionModel, probe: ProbeConfig) -> ProbeReport:
    """Residuals of the denoising queries and recall of the decoded boxes on held-out frames."""
    config = model.config
    if config.detection.num_dn_groups <= 0:
        raise InvalidArgument("config", "the probe reads the denoising queries; num_dn_groups must be > 0")
    model.eval()
    frames = torch.Generator().manual_seed(probe.seed + 1_000_003)  # another stream than training's
    noise = torch.Generator().manual_seed(probe.seed + 7)
    noise_err: list[Tensor] = []
    layer_err: list[list[Tensor]] = [[] for _ in range(config.detection.decoder.num_layers)]
    distances: dict[float, list[Tensor]] = {0.0: [], 0.3: []}
    for _ in range(max(1, probe.eval_frames // probe.batch_size)):
        batch = probe_batch(config, probe, frames, t_ns=0)
        targets = Targets.from_batch(batch, config)
        dn = make_denoising(targets.boxes, targets.box_labels, config.detection, noise)
        assert dn is not None  # every probe frame holds boxes
        output = model(ModelInputs.from_batch(batch), None, dn=dn)
        positive = dn.positive
        target = dn.box_targets[positive]  # (K, 10)
        noise_err.append(_errors(dn.anchors[positive], target))
        for i, layer in enumerate(output.detection.denoising):
            layer_err[i].append(_errors(layer.boxes.float()[positive], target))
        # The anchors cannot see the denoising queries, so this pass's anchor outputs are the plain ones.
        for b, det in enumerate(decode_detections(output.detection, config.detection.num_output)):
            gt = batch.box_center_m[b, :, :2]
            for threshold, store in distances.items():
                kept = det.center_m[det.score >= threshold, :2]
                far = torch.full((gt.shape[0],), math.inf)
                store.append(torch.cdist(gt, kept).min(dim=1).values if kept.shape[0] else far)
    recall = {}
    for threshold, store in distances.items():
        d = torch.cat(store)
        for radius in (1.0, 2.0):
            recall[f"score>={threshold:g}, within {radius:g} m"] = float((d < radius).float().mean())

    def mean(parts: list[Tensor]) -> tuple[float, ...]:
        return tuple(float(v) for v in torch.cat(parts).mean(dim=0))

    return ProbeReport(mean(noise_err), tuple(mean(e) for e in layer_err), recall)


def run_probe(model: PerceptionModel, probe: ProbeConfig, out_dir: Path | None = None) -> ProbeReport:
    """Train `model` on fresh probe frames for `probe.steps` steps, then score it.

    Args:
        model: a freshly built model (its config picks cameras, image size and head).
        probe: the probe's settings.
        out_dir: where the trainer writes `metrics.csv` and `last.pt` (None: nowhere).
    """
    started = time.perf_counter()
    torch.manual_seed(probe.seed)
    train = TrainConfig(
        lr=probe.lr,
        backbone_lr_mult=1.0,
        warmup_steps=min(10, probe.steps),
        total_steps=probe.steps,
        grid_mask=False,
        log_every=max(1, probe.steps // 40),
        seed=probe.seed,
    )
    trainer = Trainer(model, train, out_dir=out_dir)
    frames = torch.Generator().manual_seed(probe.seed)
    # Timestamps stay equal, so no frame continues another: the temporal bank cannot carry answers over.
    trainer.fit(
        lambda epoch: (probe_batch(model.config, probe, frames, t_ns=0) for _ in range(probe.steps)),
        progress=False,
    )
    report = score(model, probe)
    return dataclasses.replace(report, steps=trainer.state.step, seconds=time.perf_counter() - started)
