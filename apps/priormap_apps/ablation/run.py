"""The ablation, stage by stage: world → prior stores → train each row → predict held-out logs → evaluate.

Each stage skips what its outputs show is done (a world with `world.json`, a log already in a store, a row
whose checkpoint reached the step budget, a predictions directory with `meta.json`), so an interrupted
run resumes where it stopped. Every row trains the same preset from the same seed for the same number of
steps; all rows are evaluated on the same samples of the held-out logs.

Layout of OUT:
    stores/<store>/      zarr map stores (train logs only)
    pca/                 PCA bases of the feature backends
    rows/<row>/row.json  the settings the row was made with (a resume with other settings is refused)
    rows/<row>/train/    checkpoint and metrics.csv
    rows/<row>/predictions/   predictions (+ provenance.json)
    rows/<row>/predictions-without-prior/   a prior row's checkpoint run with its prior removed
    eval/                the evaluator's report, PR curves per row
    results.json, results.md, *.png
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from priormap.errors import FailedPrecondition
from priormap_apps.ablation.config import REMOVED, ROWS, WITHOUT_PRIOR, AblationConfig, RowSpec
from priormap_apps.ablation.records import claim_directory
from priormap_apps.ablation.stores import build_stores, store_dir

if TYPE_CHECKING:
    from priormap_perception.train.run import TrainRun

Say = Callable[[str], None]
MIN_BOX_POINTS = 1  # `TrainRun.min_box_points` of every row


def say_stdout(message: str) -> None:
    """Progress line on stdout."""
    print(f"[ablation] {message}", flush=True)


def ensure_world(config: AblationConfig, world: Path, say: Say) -> None:
    """Generate the world unless `world/world.json` exists; an existing world must match the config."""
    meta_path = world / "world.json"
    if meta_path.is_file():
        recorded = json.loads(meta_path.read_text()).get("config", {})
        expected = {
            "seed": config.world_seed,
            "num_logs": config.num_logs,
            "num_frames": config.num_frames,
            "width_px": config.width_px,
            "val_logs": config.val_logs,
        }
        differs = {k: (recorded.get(k), v) for k, v in expected.items() if recorded.get(k) != v}
        if differs:
            raise FailedPrecondition(
                "world", f"{world} was generated with other settings (found, wanted): {differs}"
            )
        written = json.loads(meta_path.read_text()).get("written_logs")
        if written is not None and len(written) != config.num_logs:
            # e.g. the demo's world: the same settings, but only the few logs the demo needs
            raise FailedPrecondition(
                "world",
                f"{world} holds {len(written)} of its {config.num_logs} logs ({written}); "
                "an ablation needs all of them: give a new --world",
            )
        say(f"world: reusing {world}")
        return
    from priormap_apps.world.generate import WorldConfig, generate_world

    started = time.perf_counter()
    cfg = WorldConfig(
        seed=config.world_seed,
        num_logs=config.num_logs,
        num_frames=config.num_frames,
        width_px=config.width_px,
        val_logs=config.val_logs,
    )
    generate_world(cfg, world, workers=2)
    say(
        f"world: generated {config.num_logs} logs x {config.num_frames} frames "
        f"in {time.perf_counter() - started:.1f} s"
    )


def _train_step(checkpoint: Path) -> int:
    from priormap_perception.train.checkpoint import read_checkpoint

    state = read_checkpoint(checkpoint).get("state") or {}
    return int(state.get("step", 0))


def row_spec(config: AblationConfig, row: RowSpec) -> dict[str, Any]:
    """Everything that decides a row's checkpoint and predictions (written to `rows/<row>/row.json`)."""
    from priormap_perception import MODEL_VERSION
    from priormap_perception.model.config_io import config_to_dict, with_overrides
    from priormap_perception.model.presets import preset

    model = with_overrides(preset(f"{config.model}:{row.variant}"), config.model_settings)
    # Rows trained on whole-log streams, or with SparseDrive's class target, keep the spec they were
    # made with before those settings existed.
    streams = {"segment": config.segment} if config.segment else {}
    ranks = {"ranks": config.ranks} if config.ranks > 1 else {}
    model_dict = config_to_dict(model)
    if model.detection.cls_target == "one":
        detection = dataclasses.asdict(model.detection)
        del detection["cls_target"]
        model_dict["detection"] = detection
    return {
        "model_version": MODEL_VERSION,
        "row": row.name,
        "store": row.store,
        "largest_k": row.largest_k,
        "steps": config.steps,
        "warmup_steps": config.warmup_steps,
        "batch_size": config.batch_size,
        "lr": config.lr,
        "seed": config.seed,
        "deterministic": True,
        "interval": config.interval,
        "model": model_dict,
        "min_box_points": MIN_BOX_POINTS,  # the boxes trained on: those av2 scores
        **streams,
        **ranks,
    }


def claim_row(config: AblationConfig, row: RowSpec, out: Path) -> None:
    """Record the row's spec, or check that what is already under `rows/<row>/` was made with it.

    Resuming a row trained with another budget or another model would mix two runs in one table, so it
    is refused; the message names the directory to delete.

    Raises:
        FailedPrecondition: the row's directory holds results of other settings (or of unknown ones).
    """
    claim_directory(
        out / "rows" / row.name,
        "row.json",
        row_spec(config, row),
        "rows",
        "delete it to retrain the row, or use another --out",
    )


def _prediction_dirs(row: RowSpec) -> tuple[str, ...]:
    """The predictions directories a finished row has under `rows/<row>/`."""
    return ("predictions",) + (("predictions" + WITHOUT_PRIOR,) if row.store is not None else ())


def with_finished_rows(config: AblationConfig, out: Path, say: Say) -> AblationConfig:
    """`config` with the rows it does not name that `out` already holds finished with its settings.

    A call that names some rows (`--rows geometry`) into a directory where others were run before then
    reports the whole table instead of replacing it with its own rows: a row joins when its `row.json`
    equals what this config would record for it and all its predictions are written. Nothing of those
    rows is retrained or predicted again (the stages skip them). Rows made with other settings, or not
    finished, stay out, and a line says so.
    """
    joined: list[str] = []
    for name, row in ROWS.items():
        directory = out / "rows" / name
        if name in config.rows or not (directory / "row.json").is_file():
            continue
        if name == "dinov3" and config.dinov3_weights is None:
            say(f"rows/{name}: not in this table (its store needs --dinov3-weights)")
            continue
        wanted = json.loads(json.dumps(row_spec(config, row)))
        if json.loads((directory / "row.json").read_text()) != wanted:
            say(f"rows/{name}: made with other settings, not in this table")
        elif not all((directory / d / "meta.json").is_file() for d in _prediction_dirs(row)):
            say(f"rows/{name}: not finished, not in this table (`--rows {name}` finishes it)")
        else:
            joined.append(name)
    if not joined:
        return config
    say(f"rows {', '.join(joined)}: finished here with these settings, kept in the table")
    rows = tuple(r for r in ROWS if r in config.rows or r in joined)
    return dataclasses.replace(config, rows=rows)


def train_run(config: AblationConfig, row: RowSpec, world: Path, out: Path, stores: Path) -> TrainRun:
    """The training run of one row: the preset with the row's variant and store, deterministic on CPU."""
    from priormap.data.av2_reader import default_depth_cache_dir
    from priormap_perception.train.run import TrainRun

    return TrainRun(
        data=world,
        out=out / "rows" / row.name / "train",
        config=f"{config.model}:{row.variant}",
        overrides=tuple(config.model_settings),
        split="train",
        store=None if row.store is None else store_dir(stores, row.store),
        largest_k=row.largest_k if row.store is not None else 0,
        depth_cache=default_depth_cache_dir(world),  # shared by every row and seed of this world
        steps=config.steps,
        warmup_steps=config.warmup_steps,
        batch_size=config.batch_size,
        lr=config.lr,
        interval=config.interval,
        seed=config.seed,
        num_workers=config.num_workers,
        checkpoint_every=100,
        log_every=max(1, min(10, config.steps // 10)),
        device="cpu",
        deterministic=True,  # paired rows then differ by their prior alone, and a rerun repeats a row
        segment=config.segment,
        min_box_points=MIN_BOX_POINTS,
        resume="auto",
    )


def train_row(config: AblationConfig, row: RowSpec, world: Path, out: Path, say: Say, stores: Path) -> Path:
    """Train one row (claimed by `claim_row`); skipped once its checkpoint is at the budget.

    One rank trains in process; more run under `torch.distributed.run`, each with its share of the batch.
    """
    from priormap_perception.train.run import train

    run = train_run(config, row, world, out, stores)
    if run.checkpoint.is_file() and _train_step(run.checkpoint) >= config.steps:
        say(f"train {row.name}: done ({config.steps} steps), skipping")
        return run.checkpoint
    ranks = f", {config.ranks} ranks" if config.ranks > 1 else ""
    store = run.store or "none"
    say(f"train {row.name}: {run.config}, store {store}, {run.steps} steps{ranks} into {run.out}")
    started = time.perf_counter()
    if config.ranks > 1:
        share = dataclasses.replace(run, batch_size=run.batch_size // config.ranks, progress=False)
        checkpoint = train_in_ranks(share, config.ranks, out / "rows" / row.name / "train.log")
    else:
        checkpoint = train(run)
    say(f"train {row.name}: {config.steps} steps in {time.perf_counter() - started:.1f} s")
    return checkpoint


def train_in_ranks(run: TrainRun, ranks: int, log: Path) -> Path:
    """`run` under `torch.distributed.run` on this machine, in `ranks` processes.

    Gloo on 127.0.0.1, `run.threads` threads and `run.batch_size` samples a step per rank; the ranks'
    output goes to `log`.

    Raises:
        FailedPrecondition: a rank failed (the log's tail says why).
    """
    from priormap.processes import free_port
    from priormap_apps.cli.train import train_argv

    launch = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", str(ranks)]
    launch += ["--master-addr", "127.0.0.1", "--master-port", str(free_port())]
    command = [*launch, "-m", "priormap_apps.cli.main", "train", *train_argv(run)]
    env = {**os.environ, "OMP_NUM_THREADS": str(run.threads), "GLOO_SOCKET_IFNAME": "lo"}
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as sink:
        done = subprocess.run(command, env=env, stdout=sink, stderr=subprocess.STDOUT, check=False)
    if done.returncode != 0:
        tail = log.read_text(errors="replace")[-2000:]
        raise FailedPrecondition("train", f"{ranks} ranks exited with {done.returncode}; {log}:\n{tail}")
    return run.checkpoint


def prior_description(row: RowSpec, config: AblationConfig) -> str:
    """The `prior` field of a row's predictions."""
    if row.store is None:
        return "none"
    spec = next(s for s in config.store_specs if s.name == row.store)
    policy = f"largest {row.largest_k} per tile" if row.largest_k else "all layers"
    return f"{spec.reconstruction} + {spec.features}, {policy} (store {row.store}, train logs only)"


class StageClock:
    """Wall seconds per stage (`with clock("name"): ...`)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        """Add the block's wall time to `stage`."""
        begun = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - begun


def stores_summary(config: AblationConfig, stores: Path, say: Say) -> dict[str, Any]:
    """The traversals of each store the rows read (what `--stores-only` leaves behind)."""
    from priormap_maptile.store import MapStore

    traversals = {
        spec.name: len(MapStore(str(store_dir(stores, spec.name)), create=False).list_manifests())
        for spec in config.store_specs
    }
    say(f"stores ready in {stores}: " + ", ".join(f"{k} {v} traversals" for k, v in traversals.items()))
    return {"stores": str(stores), "traversals": traversals}


def run_ablation(
    config: AblationConfig,
    world: Path,
    out: Path,
    say: Say = say_stdout,
    stores: Path | None = None,
    stores_only: bool = False,
) -> dict[str, Any]:
    """Run (or resume) every stage; returns the results object also written to `out/results.json`.

    `stores` (default `out/stores`) is where the prior stores are read and, where missing, built: another
    run's stores of the same world serve a run with another training seed without rebuilding them.
    `stores_only` stops once the world and the rows' stores exist (hours of CPU, before any training);
    it returns the stores' directory and their traversals instead of results.
    """
    from priormap_apps.ablation.predict import predict_row
    from priormap_apps.ablation.report import evaluate_rows, write_results

    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    clock = StageClock()
    say(f"preset {config.preset}: rows {', '.join(config.rows)}; world {world}; out {out}")
    with clock("world"):
        ensure_world(config, world, say)
    stores = stores or out / "stores"
    if stores_only:  # no row is claimed: the stores serve runs of any model settings
        with clock("stores"):
            build_stores(config, world, stores, say)
        return stores_summary(config, stores, say)
    for row in config.row_specs:  # before hours of stores and training, not after
        claim_row(config, row, out)
    config = with_finished_rows(config, out, say)
    with clock("stores"):
        build_stores(config, world, stores, say)
    predictions: dict[str, Path] = {}
    for row in config.row_specs:
        with clock(f"train {row.name}"):
            checkpoint = train_row(config, row, world, out, say, stores)
        runs = [(row.name, "predictions", row.store, prior_description(row, config))]
        if row.store is not None:  # the same checkpoint without its prior: does the row use it?
            runs.append((row.name + WITHOUT_PRIOR, "predictions" + WITHOUT_PRIOR, None, REMOVED))
        for name, directory, store, prior in runs:
            pred_dir = out / "rows" / row.name / directory
            if (pred_dir / "meta.json").is_file():
                say(f"predict {name}: done, skipping")
            else:
                with clock(f"predict {name}"):
                    summary = predict_row(
                        checkpoint,
                        world,
                        pred_dir,
                        row=name,
                        prior=prior,
                        store=None if store is None else store_dir(stores, store),
                        largest_k=row.largest_k,
                        interval=config.interval,
                    )
                say(
                    f"predict {name}: {summary.samples} held-out samples, map BEV channels "
                    f"{summary.map_bev_channels}, {summary.seconds:.1f} s"
                )
            predictions[name] = pred_dir
    with clock("evaluate"):
        evaluated = evaluate_rows(config, world, out, predictions, say, stores)
    results = write_results(
        config, out, evaluated, predictions, clock.seconds, time.perf_counter() - started, say
    )
    say(f"done in {time.perf_counter() - started:.1f} s: {out / 'results.md'}")
    return results
