"""The end-to-end demo on the embedded default: every service a local process, Zenoh on loopback.

world      render one held-out drive of the `small` ablation world and the earlier drives of its streets
services   start the map-tile service, a map-builder worker and (later) the perception service
prior      submit the earlier drives to the worker: plane-sweep reconstruction from the images alone
model      the shipped `small:geometry` checkpoint, trained on that world's training drives by a documented
           command (`models/README.md`); the held-out drive was in none of its training data
replay     warm the perception service up, then stream the held-out drive through it with and without the
           prior
evaluate   AV2 detection metrics and vectorized-map mAP for both runs; BEV, prior and PR plots; HTML report
record     a Rerun recording of the held-out drive with the prior it read and the predictions
stop       stop every service; nothing is left running
"""

from __future__ import annotations

import hashlib
import json
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

from priormap.errors import InvalidArgument, NotFound
from priormap.processes import NatsServer, ServiceProcess, free_port

T = TypeVar("T")


REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CHECKPOINT = REPO_ROOT / "models" / "small-geometry" / "last.pt"


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo; the defaults fit in a few minutes on a 2-core CPU.

    The world is the `small` ablation preset's (`priormap_apps.ablation.config.small`): the demo renders only
    `val_log`, a drive held out of the checkpoint's training, and the `prior_logs` training drives that
    share most of its streets, byte for byte as in that world.

    Attributes:
        workdir: where everything goes (`world/`, `map.zarr`, `report/`, ...).
        checkpoint: the perception checkpoint (trained on the world's training drives with their prior).
        val_log: index of the held-out drive in the world.
        prior_logs: earlier drives built into the prior map.
        builder_frame_stride: the map builder uses every n-th frame.
        builder_max_frames: frames per drive the map builder reconstructs (0: all).
        planesweep_planes: depth hypotheses of the plane sweep (as the checkpoint's training stores).
        replay_interval: replay every n-th sweep of the held-out drive.
        vehicles: simulated vehicles replaying it.
        warmup_frames: frames per vehicle and run sent first and left out of every figure.
        fresh: regenerate everything (ignore caches).
    """

    workdir: Path = Path("data/demo")
    checkpoint: Path = DEFAULT_CHECKPOINT
    val_log: int = 13
    prior_logs: int = 3
    builder_frame_stride: int = 2
    builder_max_frames: int = 0
    planesweep_planes: int = 32
    replay_interval: int = 2
    vehicles: int = 2
    warmup_frames: int = 2
    fresh: bool = False


def _say(message: str) -> None:
    print(f"[demo] {message}", flush=True)


def _digest(data: object) -> str:
    return hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:12]


class Demo:
    """Runs the stages in order; `stop()` always runs (every process started is stopped)."""

    def __init__(self, config: DemoConfig) -> None:
        self.config = config
        self.root = config.workdir.resolve()
        self.world = self.root / "world"
        self.store = self.root / "map.zarr"
        self.logs_dir = self.root / "logs"
        self.report = self.root / "report"
        self.processes: list[ServiceProcess] = []
        self.zenoh = f"tcp/127.0.0.1:{free_port()}"
        self.maptile_target = f"127.0.0.1:{free_port()}"
        self.builder_target = f"127.0.0.1:{free_port()}"
        self.perception_target = f"127.0.0.1:{free_port()}"
        self.timings: dict[str, float] = {}

    # ---------------------------------------------------------------- stages

    def run(self) -> dict[str, Any]:
        """Every stage; returns the summary written to `report/summary.json`."""
        started = time.perf_counter()
        checkpoint = self._timed("model", self.model_checkpoint)  # before minutes of work, not after
        previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)  # so `finally` stops the services
        try:
            self._timed("world", self.make_world)
            self._timed("services", self.start_map_services)
            self._timed("prior", self.build_prior)
            self._timed("perception", lambda: self.start_perception(checkpoint))
            runs = self._timed("replay", self.replay)
            summary = self._timed("evaluate", lambda: self.evaluate(runs))
            recording = self._timed("record", lambda: self.record(runs["prior"]))
            summary["files"].append(str(recording.relative_to(self.report)))
        finally:
            self.stop()
            signal.signal(signal.SIGTERM, previous)
        self.timings["total"] = time.perf_counter() - started
        summary["timings_s"] = self.timings
        (self.report / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        self.write_html(summary)
        _say(f"done in {self.timings['total'] / 60:.1f} min; report: {self.report / 'index.html'}")
        return summary

    def _timed(self, name: str, fn: Callable[[], T]) -> T:
        start = time.perf_counter()
        result = fn()
        self.timings[name] = time.perf_counter() - start
        return result

    def world_config(self) -> Any:
        """The `small` ablation preset's world."""
        from priormap_apps.ablation.config import small
        from priormap_apps.world.generate import WorldConfig

        a = small()
        return WorldConfig(
            seed=a.world_seed,
            num_logs=a.num_logs,
            num_frames=a.num_frames,
            width_px=a.width_px,
            val_logs=a.val_logs,
        )

    def make_world(self) -> None:
        """Render the held-out drive and the earlier drives of its streets, unless already there."""
        from priormap_apps.world.generate import GENERATOR_VERSION, logs_sharing_streets

        c, world = self.config, self.world_config()
        if world.num_logs - world.val_logs > c.val_log or c.val_log >= world.num_logs:
            raise RuntimeError(f"log {c.val_log} is not a held-out drive of the checkpoint's world")
        logs = sorted([*logs_sharing_streets(world, c.val_log, c.prior_logs), c.val_log])
        wanted = {"world": asdict(world), "logs": logs, "generator_version": GENERATOR_VERSION}
        marker = self.root / "world.params.json"
        if c.fresh and self.root.exists():
            shutil.rmtree(self.root)
        if self.world.exists() and marker.exists() and json.loads(marker.read_text()) == wanted:
            _say(f"reusing the world in {self.world}")
        else:
            if self.world.exists():
                shutil.rmtree(self.world)
            _say(
                f"rendering drives {logs} of the checkpoint's world (seed {world.seed}): held-out drive "
                f"{c.val_log} and the earlier drives of its streets, 7 cameras at {world.width_px} px"
            )
            self._priormap(
                "world",
                "generate",
                "--out",
                str(self.world),
                *("--seed", str(world.seed), "--num-logs", str(world.num_logs)),
                *("--frames", str(world.num_frames), "--width", str(world.width_px)),
                *("--num-val-logs", str(world.val_logs), "--only-logs", *map(str, logs)),
            )
            marker.write_text(json.dumps(wanted))
        # The prior is rebuilt on every run: it is what the demo shows.
        for stale in (self.store, self.root / "nats", self.root / "pca"):
            if stale.exists():
                shutil.rmtree(stale)

    def _priormap(self, *args: str) -> None:
        done = subprocess.run([sys.executable, "-m", "priormap_apps.cli.main", *args], check=False)
        if done.returncode != 0:
            raise RuntimeError(f"`priormap {' '.join(args)}` failed with code {done.returncode}")

    def _start(self, name: str, args: list[str], target: str, env: dict[str, str] | None = None) -> None:
        service = ServiceProcess(name, args, self.logs_dir / f"{name}.log", env)
        self.processes.append(service)
        service.wait_healthy(target)

    def start_map_services(self) -> None:
        """The map-tile service (listening for Zenoh peers), the job queue's nats-server and one worker."""
        mt_port = self.maptile_target.rsplit(":", 1)[1]
        _say(f"starting the map-tile service (gRPC {self.maptile_target}, Zenoh {self.zenoh})")
        self._start(
            "maptile",
            [
                "serve",
                "maptile",
                "--store",
                str(self.store),
                "--grpc-port",
                mt_port,
                "--http-port",
                str(free_port()),
                "--zenoh-listen",
                self.zenoh,
            ],
            self.maptile_target,
        )
        nats = NatsServer(self.root / "nats", self.logs_dir / "nats.log")
        self.processes.append(nats)
        nats.wait_ready()
        b_port = self.builder_target.rsplit(":", 1)[1]
        _say(f"starting a map-builder worker (gRPC {self.builder_target}, job queue {nats.url})")
        self._start(
            "mapbuilder",
            [
                "serve",
                "mapbuilder",
                "--nats-url",
                nats.url,
                "--data-root",
                str(self.world),
                "--pca-dir",
                str(self.root / "pca"),
                "--maptile",
                self.maptile_target,
                "--grpc-port",
                b_port,
                "--zenoh-connect",
                self.zenoh,
                "--backend",
                "planesweep",
                "--features",
                "none",
            ],
            self.builder_target,
            env={"PRIORMAP_MAPBUILDER_PLANESWEEP_PLANES": str(self.config.planesweep_planes)},
        )

    def _split_logs(self, split: str) -> list[Path]:
        return sorted(p for p in (self.world / split).iterdir() if p.is_dir())

    def build_prior(self) -> None:
        """Submit every training drive to the worker and wait for their commits."""
        from priormap_client.jobs import MapBuilderClient, state_name

        c = self.config
        drives = self._split_logs("train")
        frames = f"at most {c.builder_max_frames} frames each" if c.builder_max_frames else "all frames"
        _say(
            f"building the prior from {len(drives)} drives (plane-sweep stereo from the images alone, "
            f"frame stride {c.builder_frame_stride}, {frames})"
        )
        with MapBuilderClient(self.builder_target) as builder:
            jobs = [
                builder.submit(
                    str(d),
                    reconstruction="planesweep",
                    features="none",
                    frame_stride=c.builder_frame_stride,
                    max_frames=c.builder_max_frames,
                )
                for d in drives
            ]
            last: dict[str, str] = {}

            def progress(current: list[Any]) -> None:
                for job in current:
                    line = f"{state_name(job.state)} {job.chunks_done}/{job.chunks_total} chunks"
                    if last.get(job.job_id) != line:
                        last[job.job_id] = line
                        _say(f"  job {job.job_id[:8]} ({Path(job.log_dir).name[:8]}): {line}")

            done = builder.wait([j.job_id for j in jobs], timeout_s=1800, poll_s=1.0, on_update=progress)
        failed = [j for j in done if state_name(j.state) != "succeeded"]
        if failed:
            raise RuntimeError(f"map building failed: {failed[0].error_field}: {failed[0].error_message}")
        for job in done:
            k = job.counts
            _say(
                f"  {Path(job.log_dir).name[:8]}: {k.points_in} points -> {k.voxels_out} voxels in "
                f"{k.layers} "
                f"tiles; plane-sweep depth vs LiDAR: median |rel err| {k.lidar_median_abs_rel:.3f}"
            )
        self.prior_jobs = [
            {
                "log": Path(j.log_dir).name,
                "voxels": j.counts.voxels_out,
                "layers": j.counts.layers,
                "lidar_median_abs_rel": j.counts.lidar_median_abs_rel,
            }
            for j in done
        ]

    def model_checkpoint(self) -> Path:
        """The shipped checkpoint, checked against the world it was trained for.

        Raises:
            NotFound: no checkpoint there.
            InvalidArgument: a checkpoint of another model.
        """
        from priormap_perception.train.checkpoint import read_checkpoint

        path = self.config.checkpoint
        if not path.is_file():
            raise NotFound(
                "checkpoint",
                f"no checkpoint at {path}; models/README.md has the command that trains it (about 2 h)",
            )
        config = read_checkpoint(path)["config"]
        if not str(config.get("name", "")).startswith("small:geometry"):
            raise InvalidArgument(
                "checkpoint", f"{path} holds {config.get('name')!r}, not a small:geometry model"
            )
        _say(f"model: {config['name']} from {path} (trained on the world's training drives only)")
        return path

    def start_perception(self, checkpoint: Path) -> None:
        """The perception service, fetching priors from the map-tile service."""
        port = self.perception_target.rsplit(":", 1)[1]
        _say(f"starting the perception service (gRPC {self.perception_target})")
        self._start(
            "perception",
            [
                "serve",
                "perception",
                "--checkpoint",
                str(checkpoint),
                "--maptile",
                self.maptile_target,
                "--grpc-port",
                port,
                "--http-port",
                str(free_port()),
                "--zenoh-connect",
                self.zenoh,
                "--max-batch",
                "4",
            ],
            self.perception_target,
        )

    def replay(self) -> dict[str, Path]:
        """The held-out drives through the perception service, with and without the prior."""
        from priormap_apps.replay import VehicleRun, frames_of_log, replay, write_predictions

        c = self.config
        out: dict[str, Path] = {}
        logs = self._split_logs("val")
        frames = {log.name: frames_of_log(self.world, "val", log.name, c.replay_interval) for log in logs}
        for label, use_prior in (("prior removed", False), ("with prior", True)):
            # A first pass warms the service up (model, tile cache); its latencies are not reported.
            warm = [
                VehicleRun(f"warmup-{i}", frames[logs[i % len(logs)].name][: c.warmup_frames])
                for i in range(c.vehicles)
            ]
            replay(self.perception_target, warm, rate_hz=0.0, use_prior=use_prior)
            runs = [VehicleRun(f"vehicle-{i}", frames[logs[i % len(logs)].name]) for i in range(c.vehicles)]
            report = replay(self.perception_target, runs, rate_hz=0.0, use_prior=use_prior)
            _say(
                f"replay {label}: {report.frames} frames from {report.vehicles} vehicles, "
                f"{report.errors} errors, "
                f"p50 {report.latency_p50_ms:.0f} ms (model {report.server_model_ms:.0f} ms), prior used on "
                f"{100 * report.prior_used_fraction:.0f}% of frames"
            )
            if report.errors:
                raise RuntimeError(f"replay {label} had {report.errors} errors: {runs[0].errors[:1]}")
            name = "prior" if use_prior else "camera"
            out[name] = write_predictions(
                runs,
                self.root / "predictions" / name,
                model="small:geometry (demo)",
                prior="map-tile service, planesweep, features none" if use_prior else "none",
                split="val",
            )
        return out

    def evaluate(self, runs: dict[str, Path]) -> dict[str, Any]:
        """Both runs on the same samples; the coverage subsets from the map's catalog."""
        from priormap.data.av2_reader import AV2Reader, ReaderConfig
        from priormap_apps.evaluation.coverage import catalog_from_address
        from priormap_apps.evaluation.predictions import read_predictions
        from priormap_apps.evaluation.report import markdown_table, write_report
        from priormap_apps.evaluation.runner import ALL, EvalSettings, evaluate_runs

        named = [
            ("prior removed", read_predictions(runs["camera"])),
            ("with prior", read_predictions(runs["prior"])),
        ]
        reader = AV2Reader(
            self.world, "val", ReaderConfig(read_images=False, read_depth=False, read_map=False)
        )
        catalog = catalog_from_address(self.maptile_target)
        report, truth = evaluate_runs(named, reader, EvalSettings(), catalog, None, progress=False)
        if self.report.exists():
            shutil.rmtree(self.report)
        written = write_report(report, self.report, truth, named, bev_samples=2)
        written.append(self.plot_prior(report.samples[len(report.samples) // 2], truth))
        table = markdown_table([(name, report.result(name, ALL)) for name, _ in named], delta=True)
        print()
        print(table)
        print()
        return {
            "table_markdown": table,
            "files": [str(Path(p).relative_to(self.report)) for p in written],
            "prior_jobs": getattr(self, "prior_jobs", []),
            "notes": list(report.notes),
        }

    def record(self, predictions: Path) -> Path:
        """A Rerun recording of the held-out drive: cameras, the prior it read, truth and predictions."""
        from priormap.data.av2_reader import AV2Reader, ReaderConfig
        from priormap.retrieval import PatchQuery
        from priormap_apps.evaluation.predictions import read_predictions
        from priormap_apps.recording import DriveSource, record_drive
        from priormap_client import MapTileClient

        reader = AV2Reader(self.world, "val", ReaderConfig(read_images=False, read_depth=False))
        log_id = reader.log_ids()[0]
        with MapTileClient(self.maptile_target) as client:

            def prior(sample: Any) -> Any:
                query = PatchQuery(
                    city=sample.city_name,
                    city_T_ego=sample.city_T_ego,
                    range_m=51.2,
                    query_time_ns=sample.timestamp_ns,
                    current_log_id=sample.log_id,
                    columns=("xyz_ego", "rgb"),
                )
                return client.get_patch(query)

            source = DriveSource(
                reader,
                log_id,
                prior=prior,
                predictions=read_predictions(predictions),
                interval=self.config.replay_interval,
            )
            done = record_drive(source, self.report / "drive.rrd")
        _say(f"Rerun recording of {log_id[:8]}: {done.path} ({done.frames} sweeps; open it with `rerun`)")
        return done.path

    def plot_prior(self, sample: tuple[str, int], truth: Any) -> Path:
        """The prior patch of one held-out sample, fetched from the map-tile service as perception does."""
        from priormap.data.av2_reader import AV2Reader, ReaderConfig
        from priormap.retrieval import PatchQuery
        from priormap_apps.evaluation.report import plot_prior_patch
        from priormap_client import MapTileClient

        log_id, timestamp_ns = sample
        reader = AV2Reader(self.world, "val", ReaderConfig(read_images=False, read_depth=False))
        query = PatchQuery(
            city=reader.city_name(log_id),
            city_T_ego=reader.city_T_ego(log_id, timestamp_ns),
            range_m=51.2,
            query_time_ns=timestamp_ns,
            current_log_id=log_id,
        )
        with MapTileClient(self.maptile_target) as client:
            patch = client.get_patch(query)
        xyz, rgb = patch.columns["xyz_ego"], patch.columns.get("rgb")
        path = self.report / f"prior_{log_id[:8]}_{timestamp_ns}.png"
        title = (
            f"prior patch the model reads: {len(xyz)} points of earlier drives, {log_id[:8]} @ {timestamp_ns}"
        )
        return plot_prior_patch(xyz, rgb, sample, truth, path, title)

    def stop(self) -> None:
        """Stop every service, last started first."""
        for service in reversed(self.processes):
            service.stop()
        if self.processes:
            _say(f"stopped {len(self.processes)} services")
        self.processes.clear()

    def write_html(self, summary: dict[str, Any]) -> None:
        """The report page (`report/index.html`)."""
        from priormap_apps.demo_report import report_page

        (self.report / "index.html").write_text(report_page(summary))


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def run_demo(config: DemoConfig) -> int:
    """Run the demo; returns the exit code."""
    Demo(config).run()
    return 0
