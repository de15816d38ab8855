"""`priormap serve <service>`: run one of the three services in the foreground.

Every flag overrides one setting of the service; an omitted flag leaves the setting to its environment
variable (prefix `PRIORMAP_MAPTILE_`, `PRIORMAP_PERCEPTION_`, `PRIORMAP_MAPBUILDER_`) or its default.
"""

from __future__ import annotations

import argparse
from typing import Any

from priormap_apps.cli.common import add_setting_argument, validated_settings

MAPTILE = ("priormap_maptile.settings", "MapTileSettings")
PERCEPTION = ("priormap_perception.serving.settings", "PerceptionSettings")

# Settings fields whose flag is not `--` + the field's name with dashes.
MAPTILE_FLAGS = {"flight_enabled": "--flight-port", "zenoh_enabled": "--no-zenoh"}
PERCEPTION_FLAGS = {"zenoh_enabled": "--no-zenoh"}


def register(subparsers: Any) -> None:
    """Add the `serve` command group."""
    serve = subparsers.add_parser("serve", help="run a service")
    services = serve.add_subparsers(dest="service", required=True, parser_class=type(serve))
    _register_maptile(services)
    _register_perception(services)
    try:  # the map-builder worker registers its own flags
        from priormap_apps.cli.ingest import register_serve
    except ImportError:
        pass
    else:
        register_serve(services)


def _register_maptile(services: Any) -> None:
    p = services.add_parser("maptile", help="the map-tile service (gRPC, REST, Zenoh)")

    def flag(name: str, field: str, text: str, **kw: Any) -> None:
        add_setting_argument(p, name, MAPTILE, field, text, **kw)

    flag("--store", "store", "map store: a local directory or s3://bucket/prefix")
    flag("--grpc-host", "grpc_host", "address the gRPC server binds")
    flag("--grpc-port", "grpc_port", "gRPC port", type=int)
    flag("--flight-port", "flight_port", "also serve patches over Arrow Flight on this port", type=int)
    flag("--http-host", "http_host", "address the REST server binds")
    flag("--http-port", "http_port", "REST port", type=int)
    flag("--zenoh-listen", "zenoh_listen", "Zenoh endpoint to listen on (repeatable)", action="append")
    flag("--zenoh-connect", "zenoh_connect", "Zenoh endpoint to connect to (repeatable)", action="append")
    flag("--zenoh-mode", "zenoh_mode", "Zenoh session mode", choices=["peer", "client", "router"])
    p.add_argument("--no-zenoh", action="store_true", help="disable the Zenoh transport")
    flag("--descriptor-dim", "descriptor_dim", "descriptor width D of a new store", type=int)
    flag("--cache-bytes", "cache_bytes", "byte budget of decoded layers", type=int)
    p.set_defaults(run=_serve_maptile)


def _register_perception(services: Any) -> None:
    p = services.add_parser("perception", help="the perception service (gRPC, REST)")

    def flag(name: str, field: str, text: str, **kw: Any) -> None:
        add_setting_argument(p, name, PERCEPTION, field, text, **kw)

    flag("--checkpoint", "checkpoint", "trained checkpoint (priormap train)")
    flag("--maptile", "maptile", "gRPC address of the map-tile service")
    flag("--device", "device", "auto, cpu, cuda or cuda:N")
    flag("--grpc-host", "grpc_host", "address the gRPC server binds")
    flag("--grpc-port", "grpc_port", "gRPC port", type=int)
    flag("--http-host", "http_host", "address the REST server binds")
    flag("--http-port", "http_port", "REST port", type=int)
    flag("--zenoh-connect", "zenoh_connect", "Zenoh endpoint to connect to (repeatable)", action="append")
    p.add_argument("--no-zenoh", action="store_true", help="disable Zenoh (no tile events)")
    flag("--max-batch", "max_batch", "frames of concurrent callers batched at most", type=int)
    flag("--batch-timeout-ms", "batch_timeout_ms", "how long a frame waits for others", type=float)
    p.set_defaults(run=_serve_perception)


def _serve_perception(args: argparse.Namespace) -> int:
    from priormap_perception.serving.main import run
    from priormap_perception.serving.settings import load_settings

    settings = validated_settings(
        load_settings,
        "PRIORMAP_PERCEPTION_",
        PERCEPTION_FLAGS,
        checkpoint=args.checkpoint,
        maptile=args.maptile,
        device=args.device,
        grpc_host=args.grpc_host,
        grpc_port=args.grpc_port,
        http_host=args.http_host,
        http_port=args.http_port,
        zenoh_connect=args.zenoh_connect,
        zenoh_enabled=False if args.no_zenoh else None,
        max_batch=args.max_batch,
        batch_timeout_ms=args.batch_timeout_ms,
    )
    run(settings)
    return 0


def _serve_maptile(args: argparse.Namespace) -> int:
    from priormap_maptile.main import run
    from priormap_maptile.settings import load_settings

    settings = validated_settings(
        load_settings,
        "PRIORMAP_MAPTILE_",
        MAPTILE_FLAGS,
        store=args.store,
        grpc_host=args.grpc_host,
        grpc_port=args.grpc_port,
        http_host=args.http_host,
        http_port=args.http_port,
        flight_enabled=True if args.flight_port is not None else None,
        flight_port=args.flight_port,
        zenoh_listen=args.zenoh_listen,
        zenoh_connect=args.zenoh_connect,
        zenoh_mode=args.zenoh_mode,
        zenoh_enabled=False if args.no_zenoh else None,
        descriptor_dim=args.descriptor_dim,
        cache_bytes=args.cache_bytes,
    )
    run(settings)
    return 0
