"""`priormap serve <service>`: run one of the three services in the foreground."""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `serve` command group."""
    serve = subparsers.add_parser("serve", help="run a service")
    services = serve.add_subparsers(dest="service", required=True, parser_class=type(serve))
    maptile = services.add_parser("maptile", help="the map-tile service (gRPC, REST, Zenoh)")
    maptile.add_argument("--store", help="local directory or s3://bucket/prefix (default ./data/map.zarr)")
    maptile.add_argument("--grpc-host")
    maptile.add_argument("--grpc-port", type=int)
    maptile.add_argument("--flight-port", type=int, help="serve patches over Arrow Flight on this port too")
    maptile.add_argument("--http-host")
    maptile.add_argument("--http-port", type=int)
    maptile.add_argument("--zenoh-listen", action="append", help="Zenoh endpoint to listen on (repeatable)")
    maptile.add_argument("--zenoh-connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
    maptile.add_argument("--zenoh-mode", choices=["peer", "client", "router"])
    maptile.add_argument("--no-zenoh", action="store_true", help="disable the Zenoh transport")
    maptile.add_argument("--descriptor-dim", type=int, help="D of a new store")
    maptile.add_argument("--cache-bytes", type=int)
    maptile.set_defaults(run=_serve_maptile)

    perception = services.add_parser("perception", help="the perception service (gRPC, REST)")
    perception.add_argument("--checkpoint", help="trained checkpoint (priormap train)")
    perception.add_argument("--maptile", help="gRPC address of the map-tile service")
    perception.add_argument("--device", help="auto, cpu, cuda or cuda:N")
    perception.add_argument("--grpc-host")
    perception.add_argument("--grpc-port", type=int)
    perception.add_argument("--http-host")
    perception.add_argument("--http-port", type=int)
    perception.add_argument("--zenoh-connect", action="append", help="Zenoh endpoint (repeatable)")
    perception.add_argument("--no-zenoh", action="store_true")
    perception.add_argument("--max-batch", type=int)
    perception.add_argument("--batch-timeout-ms", type=float)
    perception.set_defaults(run=_serve_perception)

    try:  # the map-builder worker registers its own flags
        from priormap.cli.ingest import register_serve
    except ImportError:
        pass
    else:
        register_serve(services)


def _validated(loader: Any, **overrides: object) -> Any:
    from pydantic import ValidationError

    from priormap.errors import InvalidArgument

    try:
        return loader(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise InvalidArgument(".".join(str(p) for p in first["loc"]), first["msg"]) from exc


def _serve_perception(args: argparse.Namespace) -> int:
    from priormap_perception.serving.main import run
    from priormap_perception.serving.settings import load_settings

    settings = _validated(
        load_settings,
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
    from pydantic import ValidationError

    from priormap.errors import InvalidArgument
    from priormap_maptile.main import run
    from priormap_maptile.settings import load_settings

    try:
        settings = load_settings(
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
    except ValidationError as exc:
        first = exc.errors()[0]
        raise InvalidArgument(".".join(str(p) for p in first["loc"]), first["msg"]) from exc
    run(settings)
    return 0
