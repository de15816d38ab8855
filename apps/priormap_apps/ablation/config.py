"""What an ablation runs: the world, the prior stores, the rows, the training budget (typed, with presets).

A row is one trained model: a preset variant (camera only, geometry-only prior, prior with descriptors)
and, for prior rows, one prior store and a layer policy. A store is one map built from the train logs with
one (reconstruction, features) pair; several rows may share a store.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from priormap.errors import InvalidArgument

Variant = Literal["no-prior", "geometry", "full"]
Reconstruction = Literal["planesweep", "oracle"]
Features = Literal["none", "oracle-semantic", "dinov3"]


@dataclass(frozen=True)
class StoreSpec:
    """One prior store.

    Attributes:
        name: directory name under `OUT/stores/`.
        reconstruction: `planesweep` (vision only) or `oracle` (the world's true depth; an upper bound).
        features: per-point descriptors the builder attaches.
    """

    name: str
    reconstruction: Reconstruction
    features: Features


@dataclass(frozen=True)
class RowSpec:
    """One row of the tables (one trained model).

    Attributes:
        name: identifier (directory name under `OUT/rows/`, `--rows` value).
        label: the table's setting column.
        variant: model variant of the `tiny` preset.
        store: the prior store it reads (None: no prior).
        largest_k: query only the k largest layers per tile (0: all layers).
    """

    name: str
    label: str
    variant: Variant
    store: str | None = None
    largest_k: int = 0

    def __post_init__(self) -> None:
        if (self.variant == "no-prior") != (self.store is None):
            raise InvalidArgument(
                "rows", f"{self.name}: a prior row needs a store and only a prior row has one"
            )


STORES: dict[str, StoreSpec] = {
    "geometry": StoreSpec("geometry", "planesweep", "none"),
    "semantic": StoreSpec("semantic", "planesweep", "oracle-semantic"),
    "dinov3": StoreSpec("dinov3", "planesweep", "dinov3"),
    "oracle": StoreSpec("oracle", "oracle", "oracle-semantic"),
}
"""Every store a row may read."""

ROWS: dict[str, RowSpec] = {
    r.name: r
    for r in (
        RowSpec("no-prior", "no prior (camera only)", "no-prior"),
        RowSpec("geometry", "prior, geometry only (features none)", "geometry", "geometry"),
        RowSpec("semantic", "prior + oracle-semantic descriptors", "full", "semantic"),
        RowSpec("dinov3", "prior + DINOv3 descriptors", "full", "dinov3"),
        RowSpec("semantic-top2", "prior + oracle-semantic, 2 largest layers per tile", "full", "semantic", 2),
        RowSpec("oracle", "oracle reconstruction + oracle-semantic (upper bound)", "full", "oracle"),
    )
}
"""Every known row, in table order."""

WITHOUT_PRIOR = "-without-prior"
"""Suffix of a prior row's run with the prior removed at inference (how much the row relies on it)."""
REMOVED = "none (removed at inference)"

DEFAULT_ROWS: tuple[str, ...] = ("no-prior", "geometry", "semantic", "semantic-top2", "oracle")
"""The rows run when `--rows` is not given (`dinov3` joins them when weights are given)."""


@dataclass(frozen=True)
class AblationConfig:
    """Everything that defines an ablation run; the same config and seed give the same numbers.

    Attributes:
        preset: the preset's name (recorded in the results).
        world_seed: seed of the synthetic world.
        num_logs: traversals in the world.
        val_logs: the last logs, held out for evaluation (their drives are in no store).
        num_frames: frames per traversal (10 Hz).
        width_px: width of the landscape cameras.
        model: perception preset every row trains (a variant suffix is added per row).
        model_settings: `section.field=value` settings applied to every row's model (`priormap train
            --set`), e.g. to rerun the table with one component switched off.
        steps: optimiser steps of every row (the same budget for all).
        warmup_steps: linear warm-up steps.
        batch_size: samples per step.
        lr: peak learning rate.
        seed: training seed (the same for every row).
        interval: keep every n-th sweep for training and evaluation (5: 2 Hz).
        rows: the rows to run, in table order.
        vision_backend: reconstruction of the vision stores (`planesweep`; `oracle` makes them upper bounds,
            which only the miniature does, to test the plumbing in seconds).
        planes: plane-sweep depth planes.
        sweep_offsets: plane-sweep source views at these timestamp offsets (same camera).
        sweep_cross_camera: also match overlapping cameras at the same timestamp (slower).
        ingest_frame_stride: the map builder uses every n-th frame of a drive.
        dinov3_weights: local DINOv3 ViT-S/16 directory (HF layout) for the `dinov3` row, or None.
        overlap_ks: the k of the coverage subsets.
        num_workers: data-loader processes of training.
        segment: training streams walk shuffled pieces of this many samples of a log (0: whole logs).
        ranks: training processes (DDP; each takes `batch_size / ranks` samples a step; one process of
            the small preset uses about 1.2 cores, and on 2 cores two ranks are no faster).
    """

    preset: str
    world_seed: int = 0
    num_logs: int = 3
    val_logs: int = 1
    num_frames: int = 6
    width_px: int = 64
    model: str = "tiny"
    model_settings: tuple[str, ...] = ()
    steps: int = 2
    warmup_steps: int = 1
    batch_size: int = 1
    lr: float = 2e-4
    seed: int = 0
    interval: int = 5
    rows: tuple[str, ...] = DEFAULT_ROWS
    vision_backend: Reconstruction = "oracle"
    planes: int = 32
    sweep_offsets: tuple[int, ...] = (-1, 1)
    sweep_cross_camera: bool = False
    ingest_frame_stride: int = 1
    dinov3_weights: Path | None = None
    overlap_ks: tuple[int, ...] = (1, 2)
    num_workers: int = 0
    segment: int = 0
    ranks: int = 1

    def __post_init__(self) -> None:
        if self.ranks < 1 or self.batch_size % self.ranks:
            raise InvalidArgument(
                "ranks", f"need ranks >= 1 dividing the batch of {self.batch_size}, got {self.ranks}"
            )
        unknown = [r for r in self.rows if r not in ROWS]
        if unknown:
            raise InvalidArgument("rows", f"unknown rows {unknown}; known: {', '.join(ROWS)}")
        if not self.rows or len(set(self.rows)) != len(self.rows):
            raise InvalidArgument("rows", f"need distinct rows, got {list(self.rows)}")
        if "dinov3" in self.rows and self.dinov3_weights is None:
            raise InvalidArgument("rows", "the dinov3 row needs --dinov3-weights (a local directory)")
        if not 1 <= self.val_logs < self.num_logs:
            raise InvalidArgument("val_logs", f"need 1 <= val_logs < logs={self.num_logs}")
        if self.num_logs - self.val_logs < 2:
            raise InvalidArgument("logs", "need at least 2 train logs (a train log's prior is the others)")
        if self.steps <= 0 or self.batch_size <= 0 or self.warmup_steps < 0:
            raise InvalidArgument("steps", "steps and batch size must be positive, warm-up >= 0")
        if self.segment < 0:
            raise InvalidArgument("segment", f"need >= 0 samples (0: whole logs), got {self.segment}")
        if not 0.0 < self.lr <= 1.0:
            raise InvalidArgument("lr", f"need a peak learning rate in (0, 1], got {self.lr}")
        if ":" in self.model:
            raise InvalidArgument("model", f"{self.model!r}: name the preset alone; rows add variants")
        from priormap_perception.model.config_io import with_overrides
        from priormap_perception.model.presets import preset as model_preset

        with_overrides(model_preset(self.model), self.model_settings)  # refuses bad presets and settings now

    @property
    def row_specs(self) -> tuple[RowSpec, ...]:
        """The rows' specs, in table order."""
        return tuple(ROWS[r] for r in self.rows)

    @property
    def store_specs(self) -> tuple[StoreSpec, ...]:
        """The stores the rows read, each once."""
        names = dict.fromkeys(r.store for r in self.row_specs if r.store is not None)
        specs = (STORES[n] for n in names if n is not None)
        return tuple(
            dataclasses.replace(s, reconstruction=self.vision_backend)
            if s.reconstruction == "planesweep"
            else s
            for s in specs
        )

    def store_settings(self) -> dict[str, object]:
        """What decides the stores' points (recorded in `stores/stores.json`): the world and the build."""
        return {
            "world_seed": self.world_seed,
            "num_logs": self.num_logs,
            "val_logs": self.val_logs,
            "num_frames": self.num_frames,
            "width_px": self.width_px,
            "vision_backend": self.vision_backend,
            "planes": self.planes,
            "sweep_offsets": list(self.sweep_offsets),
            "sweep_cross_camera": self.sweep_cross_camera,
            "ingest_frame_stride": self.ingest_frame_stride,
        }

    def to_json(self) -> dict[str, object]:
        """A JSON-able dict (written into the results)."""
        out = dataclasses.asdict(self)
        out["dinov3_weights"] = None if self.dinov3_weights is None else "(given)"
        out["rows"] = list(self.rows)
        out["overlap_ks"] = list(self.overlap_ks)
        out["sweep_offsets"] = list(self.sweep_offsets)
        out["model_settings"] = list(self.model_settings)
        return out


def miniature() -> AblationConfig:
    """Seconds per stage: 3 logs x 6 frames at 64 px, oracle stores, 2 steps (for `make test`; noise only)."""
    return AblationConfig(preset="miniature")


def standard() -> AblationConfig:
    """The documented budget on a 2-core CPU (see docs/results.md for the measured time)."""
    return AblationConfig(
        preset="standard",
        world_seed=0,
        num_logs=8,
        val_logs=2,
        num_frames=40,
        width_px=96,
        steps=600,
        warmup_steps=20,
        batch_size=2,
        lr=2e-3,
        interval=2,
        vision_backend="planesweep",
        planes=32,
        ingest_frame_stride=2,
        num_workers=0,
    )


def small() -> AblationConfig:
    """The `small` model on a world of its image size: 16 logs of 60 frames at 192 px, 4 held out.

    The budget keeps a row under two hours on a 2-core CPU (docs/results.md has the measured times).
    Training streams walk shuffled pieces of 4 samples: whole logs gave each batch slot 30 steps of
    near-identical frames, and pieces raised held-out map mAP from 0.33 to 0.46 (docs/results.md, gate 3;
    not paired by world); `--segment 0` trains on whole logs again.
    """
    return AblationConfig(
        preset="small",
        world_seed=0,
        num_logs=16,
        val_logs=4,
        num_frames=60,
        width_px=192,
        model="small",
        steps=4000,
        warmup_steps=200,
        batch_size=2,
        lr=1e-3,
        interval=2,
        vision_backend="planesweep",
        planes=32,
        ingest_frame_stride=2,
        num_workers=1,
        segment=4,
    )


PRESETS = {"miniature": miniature, "standard": standard, "small": small}


def preset(
    name: str,
    *,
    steps: int | None = None,
    rows: tuple[str, ...] | None = None,
    dinov3_weights: Path | None = None,
    seed: int | None = None,
    model: str | None = None,
    model_settings: tuple[str, ...] = (),
    planes: int | None = None,
    sweep_offsets: tuple[int, ...] | None = None,
    sweep_cross_camera: bool | None = None,
    num_logs: int | None = None,
    val_logs: int | None = None,
    lr: float | None = None,
    segment: int | None = None,
    ranks: int | None = None,
) -> AblationConfig:
    """A preset by name with overrides; the `dinov3` row joins the default rows when weights are given.

    Raises:
        InvalidArgument: unknown preset, row or inconsistent overrides.
    """
    if name not in PRESETS:
        raise InvalidArgument("preset", f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    config = PRESETS[name]()
    changes: dict[str, object] = {}
    if seed is not None:
        changes["seed"] = seed
    if model is not None:
        changes["model"] = model
    if model_settings:
        changes["model_settings"] = tuple(model_settings)
    for key, value in (
        ("planes", planes),
        ("sweep_offsets", None if sweep_offsets is None else tuple(sweep_offsets)),
        ("sweep_cross_camera", sweep_cross_camera),
        ("num_logs", num_logs),
        ("val_logs", val_logs),
        ("lr", lr),
        ("segment", segment),
        ("ranks", ranks),
    ):
        if value is not None:
            changes[key] = value
    if steps is not None:
        changes["steps"] = steps
        changes["warmup_steps"] = min(config.warmup_steps, max(0, steps // 4))
    if dinov3_weights is not None:
        changes["dinov3_weights"] = dinov3_weights
    if rows is not None:
        changes["rows"] = tuple(rows)
    elif dinov3_weights is not None:
        changes["rows"] = tuple(r for r in ROWS if r in DEFAULT_ROWS or r == "dinov3")
    return dataclasses.replace(config, **changes)  # type: ignore[arg-type]  # fields are validated in __post_init__
