"""In-process inference of one trained row on the held-out logs, in the evaluators' predictions format.

Samples run log by log in time order, carrying the temporal instance memory within a log (as a vehicle
stream would). For a prior row every sample's patch comes from the row's store with the row's layer
policy; the traversals that fed each patch are recorded in `provenance.json`, so a reader (and the test)
can check that no held-out log saw its own drive.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm import tqdm

from priormap.data.augment import ImageAugConfig
from priormap.data.av2_reader import AV2Reader
from priormap.data.dataset import DETECTION_CLASSES, AV2Dataset, DatasetConfig, collate
from priormap.data.samples import Sample
from priormap.data.splits import build_index
from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF32
from priormap_apps.evaluation.predictions import PredictionWriter
from priormap_apps.evaluation.prior_coverage import map_coverage
from priormap_perception.model.config import ModelConfig
from priormap_perception.model.decode import (
    SPARSEDRIVE,
    BoxDecoding,
    Detections,
    MapElements,
    decode_detections,
    decode_map,
)
from priormap_perception.model.heads.detection import InstanceMemory
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.prior import (
    PLAIN_PATCH,
    PatchOptions,
    PriorLayout,
    ServicePriorProvider,
    pack_patch,
    prior_box_m,
)
from priormap_perception.train.checkpoint import load_model

if TYPE_CHECKING:
    from priormap_maptile.service import MapTileService


class RecordingProvider(ServicePriorProvider):
    """A `ServicePriorProvider` that remembers, per sample, its point count, traversals and map coverage."""

    def __init__(
        self, service: Any, layout: PriorLayout, largest_k: int = 0, options: PatchOptions = PLAIN_PATCH
    ) -> None:
        super().__init__(
            service,
            layout.descriptor_dim,
            largest_k=largest_k,
            traversal_count=layout.traversal_count,
            options=options,
        )
        self.sources: dict[tuple[str, int], dict[str, Any]] = {}

    def __call__(self, sample: Sample) -> NDArrayF32:
        """Packed points of the sample's patch, after recording where they came from and what they cover."""
        patch = self.patch(sample)
        packed = pack_patch(patch, self.layout)
        lines = sample.map_polylines
        self.sources[(sample.log_id, sample.timestamp_ns)] = {
            "prior_points": patch.point_count,
            "traversals": sorted({pl.layer.log_id for pl in patch.layers}),
            "excluded": sorted(patch.excluded_traversal_ids),
            "map_coverage": None if lines is None else map_coverage(packed[:, :2], lines.points_m),
        }
        return packed


@dataclass(frozen=True)
class PredictSummary:
    """What one prediction run did."""

    samples: int
    map_bev_channels: int
    seconds: float


def predict_row(
    checkpoint: Path,
    world: Path,
    out: Path,
    *,
    row: str,
    prior: str,
    store: Path | None,
    largest_k: int,
    interval: int,
    split: str = "val",
    log_ids: list[str] | None = None,
    decoding: BoxDecoding = SPARSEDRIVE,
    patch_options: PatchOptions = PLAIN_PATCH,
    temporal: bool = True,
) -> PredictSummary:
    """Run a checkpoint on every `interval`-th sweep of `split` and write `out/` and `out/provenance.json`.

    Args:
        checkpoint: the row's `last.pt`.
        world: dataset root.
        out: predictions directory (written atomically by the writer).
        row: the row's name (recorded in `meta.json`).
        prior: the prior's description (`none` without one).
        store: the row's prior store, or None.
        largest_k: layer policy of the queries (0: all layers).
        interval: keep every n-th of each log's sweeps that have an image of every ring camera.
        split: the held-out split.
        log_ids: only these logs of the split (None: all).
        decoding: how boxes are scored and thinned (recorded in `meta.json`; SparseDrive's by default).
        patch_options: how each prior patch is asked for (merged, with contradicted points).
        temporal: carry the instance memory from sample to sample within a log (False: every sample
            alone, as a first frame).
    """
    return predict_decodings(
        checkpoint,
        world,
        {out: (row, decoding)},
        prior=prior,
        store=store,
        largest_k=largest_k,
        interval=interval,
        split=split,
        log_ids=log_ids,
        patch_options=patch_options,
        temporal=temporal,
    )


def predict_decodings(
    checkpoint: Path,
    world: Path,
    outputs: Mapping[Path, tuple[str, BoxDecoding]],
    *,
    prior: str,
    store: Path | None,
    largest_k: int,
    interval: int,
    split: str = "val",
    log_ids: list[str] | None = None,
    patch_options: PatchOptions = PLAIN_PATCH,
    temporal: bool = True,
) -> PredictSummary:
    """`predict_row` for several box decodings in one pass of the model.

    The model runs once per sample and its boxes are decoded once per output directory (`outputs`:
    directory -> (row name, decoding)). The polylines and the provenance are the same in every output.
    """
    import time

    started = time.perf_counter()
    model = load_model(checkpoint, "cpu")
    config = model.config
    service, provider = _prior_source(config, store, largest_k, patch_options)
    reader = AV2Reader(world, split)
    keys = build_index(reader, log_ids, interval=interval, with_images=True)
    h, w = config.image_hw
    dataset = AV2Dataset(
        [reader],
        keys,
        DatasetConfig(
            image=ImageAugConfig(w, h),
            bev=None,
            train=False,
            prior_box_m=None if provider is None else prior_box_m(config),
        ),
        prior_provider=provider,
    )
    writers = _writers(outputs, config, checkpoint, prior, largest_k, split, temporal)
    try:
        map_bev_channels = _predict_samples(model, dataset, outputs, writers, temporal)
    finally:
        if service is not None:
            service.close()
    samples = [
        {"log_id": log, "timestamp_ns": ts, **(provider.sources[(log, ts)] if provider else {})}
        for log, ts in ((k.log_id, k.timestamp_ns) for k in keys)
    ]
    _finish_outputs(outputs, writers, map_bev_channels, samples)
    return PredictSummary(len(keys), map_bev_channels, time.perf_counter() - started)


def _prior_source(
    config: ModelConfig, store: Path | None, largest_k: int, options: PatchOptions = PLAIN_PATCH
) -> tuple[MapTileService | None, RecordingProvider | None]:
    """The map-tile service on the row's store and the provider reading it (both None without a store)."""
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    if store is None:
        return None, None
    if config.map_encoder is None:
        raise InvalidArgument("store", f"{config.name} has no map encoder; a store cannot be its prior")
    layout = PriorLayout.of(config.map_encoder)
    service = MapTileService(MapStore(str(store), create=False))
    return service, RecordingProvider(service, layout, largest_k, options)


def _writers(
    outputs: Mapping[Path, tuple[str, BoxDecoding]],
    config: ModelConfig,
    checkpoint: Path,
    prior: str,
    largest_k: int,
    split: str,
    temporal: bool,
) -> dict[Path, PredictionWriter]:
    """A writer per output directory, into `<out>.partial` until the run is done."""
    return {
        out: PredictionWriter(
            out.parent / (out.name + ".partial"),
            model=f"{config.name} ({row})",
            prior=prior,
            config={
                "row": row,
                "largest_k": largest_k,
                "temporal": temporal,
                "checkpoint": checkpoint.name,
                "box_decoding": decoding.to_json(),
            },
            split=split,
        )
        for out, (row, decoding) in outputs.items()
    }


def _predict_samples(
    model: PerceptionModel,
    dataset: AV2Dataset,
    outputs: Mapping[Path, tuple[str, BoxDecoding]],
    writers: Mapping[Path, PredictionWriter],
    temporal: bool = True,
) -> int:
    """Run the model on every sample; returns the map BEV's channels.

    With `temporal`, the instance memory is carried from sample to sample within a log.
    """
    config = model.config
    memory: InstanceMemory | None = None
    previous: tuple[str, int] | None = None
    map_bev_channels = 0
    with torch.no_grad():
        for index in tqdm(range(len(dataset)), desc="predict", unit="sample", file=sys.stderr):
            batch = collate([dataset[index]])
            log_id, timestamp_ns = batch.log_ids[0], int(batch.timestamps_ns[0])
            follows = previous is not None and previous[0] == log_id and previous[1] < timestamp_ns
            continues = temporal and follows
            inputs = ModelInputs.from_batch(batch, "cpu", torch.tensor([continues]))
            output = model(inputs, memory if continues else None)
            memory, previous = output.memory, (log_id, timestamp_ns)
            map_bev_channels = 0 if output.map_bev is None else int(output.map_bev.shape[1])
            elements = decode_map(output.mapping, config.mapping.num_output)[0]
            for out, (_, decoding) in outputs.items():
                det = decode_detections(output.detection, config.detection.num_output, decoding=decoding)[0]
                _add_sample(writers[out], log_id, timestamp_ns, det, elements)
    return map_bev_channels


def _add_sample(
    writer: PredictionWriter, log_id: str, timestamp_ns: int, det: Detections, elements: MapElements
) -> None:
    """One sample's boxes and polylines, in float64."""
    f64 = np.float64
    writer.add_detections(
        log_id,
        timestamp_ns,
        det.center_m.numpy().astype(f64),
        det.size_lwh_m.numpy().astype(f64),
        det.yaw_rad.numpy().astype(f64),
        [DETECTION_CLASSES[int(c)] for c in det.label],
        det.score.numpy().astype(f64),
        det.velocity_mps.numpy().astype(f64),
    )
    writer.add_map(
        log_id,
        timestamp_ns,
        elements.points_m.numpy().astype(f64),
        elements.label.numpy().astype(np.int64),
        elements.score.numpy().astype(f64),
    )


def _finish_outputs(
    outputs: Mapping[Path, tuple[str, BoxDecoding]],
    writers: Mapping[Path, PredictionWriter],
    map_bev_channels: int,
    samples: list[dict[str, Any]],
) -> None:
    """Close each writer, add its `provenance.json` and move it in place of an earlier output."""
    for out, (row, _) in outputs.items():
        partial = writers[out].close()
        provenance = {"row": row, "map_bev_channels": map_bev_channels, "samples": samples}
        (partial / "provenance.json").write_text(json.dumps(provenance, indent=1))
        if out.exists():
            import shutil

            shutil.rmtree(out)
        partial.rename(out)
