"""`priormap ingest LOG_DIR` (build a drive's prior-map layers and write them) and `serve mapbuilder`."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from priormap_apps.cli.common import WRITE_TOKEN, add_setting_argument, add_token_argument, validated_settings

DEFAULT_MAPTILE = os.environ.get("PRIORMAP_MAPTILE_ADDR", "127.0.0.1:50051")
MAPBUILDER = ("priormap_mapbuilder.settings", "MapBuilderSettings")
BACKENDS = ("planesweep", "pi3x", "oracle")
FEATURES = ("none", "oracle-semantic", "dinov3")
# Settings fields of `serve mapbuilder` whose flag is not `--` + the field's name with dashes.
SERVE_FLAGS = {
    "data_roots": "--data-root",
    "cities": "--city",
    "maptile_target": "--maptile",
    "grpc_enabled": "--no-grpc",
    "worker_enabled": "--no-worker",
    "zenoh_enabled": "--no-zenoh",
    "lease_timeout_s": "--lease-timeout",
    "poll_interval_s": "--poll-interval",
    "default_reconstruction": "--backend",
    "default_features": "--features",
}


def register(subparsers: Any) -> None:
    """Add the `ingest` command."""
    p = subparsers.add_parser("ingest", help="build a drive's prior-map layers and write them to the map")
    p.add_argument("log_dir", type=Path, help="AV2-layout log directory <root>/<split>/<log_id>")
    p.add_argument(
        "--backend",
        default="planesweep",
        choices=list(BACKENDS),
        help="reconstruction (oracle: synthetic ground truth, an upper bound)",
    )
    p.add_argument(
        "--features",
        default="none",
        choices=list(FEATURES),
        help="per-point features (oracle-semantic: synthetic classes, an upper bound)",
    )
    p.add_argument(
        "--maptile", default=DEFAULT_MAPTILE, help="map-tile gRPC address (env PRIORMAP_MAPTILE_ADDR)"
    )
    add_token_argument(p, WRITE_TOKEN, "map-tile write token")
    p.add_argument("--cameras", nargs="+", default=None, help="cameras to use (default: the 7 ring cameras)")
    p.add_argument("--frames-per-chunk", type=int, default=12, help="frames reconstructed together")
    p.add_argument("--frame-stride", type=int, default=1, help="use every n-th frame")
    p.add_argument("--max-frames", type=int, default=0, help="frames of the drive at most (0: all)")
    p.add_argument("--oracle-noise", type=float, default=0.0, help="relative depth noise of --backend oracle")
    p.add_argument("--pca-dir", type=Path, default=Path("data/pca"), help="versioned PCA bases")
    p.add_argument("--pca-version", default="", help="basis to use (default: the feature backend's current)")
    p.add_argument(
        "--data-root",
        action="append",
        default=[],
        help="confine LOG_DIR to these roots (repeatable; default: anywhere)",
    )
    p.add_argument(
        "--city", action="append", default=[], help="accepted city codes (repeatable; default any)"
    )
    p.add_argument(
        "--pi3x-weights", type=Path, default=None, help="local Pi3X model.safetensors (or its dir)"
    )
    p.add_argument(
        "--dinov3-weights", type=Path, default=None, help="local DINOv3 ViT-S/16 directory (HF layout)"
    )
    p.add_argument("--device", default="cpu", help="torch device of the reconstruction")
    p.add_argument("--planes", type=int, default=128, help="plane-sweep depth planes")
    p.add_argument(
        "--threads", type=int, default=0, help="compute threads (torch, voxel grid; 0: every CPU it has)"
    )
    p.add_argument("--dry-run", action="store_true", help="build only, write nothing")
    p.add_argument("--json", action="store_true", help="print the job result as JSON")
    p.set_defaults(run=run_ingest)


def run_ingest(args: argparse.Namespace) -> int:
    """Build and write one drive with a progress bar."""
    from tqdm import tqdm

    from priormap.data import RING_CAMERAS
    from priormap_mapbuilder.builder import (
        BuilderEnvironment,
        IngestOptions,
        LayerWriter,
        build_drive,
        summary,
    )
    from priormap_mapbuilder.pipeline import StageCounts
    from priormap_mapbuilder.reconstruction.planesweep import PlaneSweepConfig
    from priormap_mapbuilder.threads import configure_threads

    configure_threads(args.threads)

    options = IngestOptions(
        reconstruction=args.backend,
        features=args.features,
        cameras=tuple(args.cameras) if args.cameras else RING_CAMERAS,
        frames_per_chunk=args.frames_per_chunk,
        frame_stride=args.frame_stride,
        max_frames=args.max_frames,
        oracle_noise_rel=args.oracle_noise,
        pca_version=args.pca_version,
    )
    env = BuilderEnvironment(
        data_roots=tuple(Path(r) for r in args.data_root),
        cities=tuple(args.city),
        pca_dir=args.pca_dir,
        pi3x_weights=args.pi3x_weights,
        dinov3_weights=args.dinov3_weights,
        device=args.device,
        planesweep=PlaneSweepConfig(num_planes=args.planes),
    )
    with tqdm(total=None, unit="chunk", desc=f"ingest {args.log_dir.name[:8]}") as bar:

        def progress(done: int, total: int, counts: StageCounts) -> None:
            bar.total = total
            bar.update(done - bar.n)
            bar.set_postfix(points=counts.kept_dynamic)

        built = build_drive(args.log_dir, options, env, progress)
    written = None if args.dry_run else LayerWriter(args.maptile, args.token).write(built)
    result = summary(built, written)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        c = result["counts"]
        label = " (ORACLE: not vision-only)" if result["oracle"] else ""
        print(
            f"{result['traversal_id']}: {result['layers']} layers, {result['points']} points{label}; "
            f"points in {c['points_in']} -> confidence {c['kept_confidence']} -> "
            f"consistency {c.get('kept_consistent', c['kept_confidence'])} -> range {c['kept_range']} -> "
            f"dynamic mask {c['kept_dynamic']} -> voxels {c['voxels_out']}; "
            f"LiDAR median |rel err| {c['lidar_median_abs_rel']}"
            + ("" if written is None else f"; committed version {written['version']}")
        )
    return 0


def register_serve(services: Any) -> None:
    """Add `serve mapbuilder` to the `serve` sub-command group."""
    p = services.add_parser("mapbuilder", help="the map-builder worker (gRPC, Zenoh)")

    def flag(name: str, field: str, text: str, **kw: Any) -> None:
        add_setting_argument(p, name, MAPBUILDER, field, text, **kw)

    flag("--nats-url", "nats_url", "NATS JetStream server(s) of the job queue, comma-separated")
    flag("--data-root", "data_roots", "drives must lie under these (repeatable)", action="append")
    flag("--city", "cities", "accepted city codes (repeatable)", action="append")
    flag("--pca-dir", "pca_dir", "versioned PCA bases")
    flag("--maptile", "maptile_target", "gRPC address of the map-tile service")
    flag("--grpc-host", "grpc_host", "address the gRPC server binds")
    flag("--grpc-port", "grpc_port", "gRPC port", type=int)
    p.add_argument("--no-grpc", action="store_true", help="Zenoh and the job queue only")
    p.add_argument("--no-worker", action="store_true", help="submit and answer queries only, run no job")
    flag("--zenoh-listen", "zenoh_listen", "Zenoh endpoint to listen on (repeatable)", action="append")
    flag("--zenoh-connect", "zenoh_connect", "Zenoh endpoint to connect to (repeatable)", action="append")
    flag("--zenoh-mode", "zenoh_mode", "Zenoh session mode", choices=["peer", "client", "router"])
    p.add_argument("--no-zenoh", action="store_true", help="disable the Zenoh transport")
    flag("--worker-id", "worker_id", "name in job records and events")
    flag("--lease-timeout", "lease_timeout_s", "seconds a job stays leased without a heartbeat", type=float)
    flag("--poll-interval", "poll_interval_s", "seconds one pull from the queue waits", type=float)
    flag("--backend", "default_reconstruction", "default reconstruction", choices=list(BACKENDS))
    flag("--features", "default_features", "default features", choices=list(FEATURES))
    flag("--pi3x-weights", "pi3x_weights", "local Pi3X model.safetensors (or its directory)")
    flag("--dinov3-weights", "dinov3_weights", "local DINOv3 ViT-S/16 directory (HF layout)")
    flag("--device", "device", "torch device of the reconstruction")
    p.set_defaults(run=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    """Run the worker in the foreground."""
    from priormap_mapbuilder.main import run
    from priormap_mapbuilder.settings import load_settings

    settings = validated_settings(
        load_settings,
        "PRIORMAP_MAPBUILDER_",
        SERVE_FLAGS,
        nats_url=args.nats_url,
        data_roots=args.data_root,
        cities=args.city,
        pca_dir=args.pca_dir,
        maptile_target=args.maptile,
        grpc_host=args.grpc_host,
        grpc_port=args.grpc_port,
        grpc_enabled=False if args.no_grpc else None,
        worker_enabled=False if args.no_worker else None,
        zenoh_listen=args.zenoh_listen,
        zenoh_connect=args.zenoh_connect,
        zenoh_mode=args.zenoh_mode,
        zenoh_enabled=False if args.no_zenoh else None,
        worker_id=args.worker_id,
        lease_timeout_s=args.lease_timeout,
        poll_interval_s=args.poll_interval,
        default_reconstruction=args.backend,
        default_features=args.features,
        pi3x_weights=args.pi3x_weights,
        dinov3_weights=args.dinov3_weights,
        device=args.device,
    )
    run(settings)
    return 0
