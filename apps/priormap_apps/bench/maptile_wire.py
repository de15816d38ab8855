"""The wire study of `priormap bench maptile`: one patch read every way, the ways interleaved.

One patch read in-process, by gRPC `GetPatch`, by Arrow Flight `DoGet` and as its raw column bytes over
a plain TCP socket on loopback (the floor of any transport), each the same number of times, interleaved
so that the load of a busy machine falls on all alike; the gRPC and Flight patches are checked to equal
the in-process one exactly.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from priormap.retrieval import Patch, PatchQuery
from priormap.typing import NDArrayAny
from priormap_apps.bench.maptile_common import free_port, latency_stats, log, start_service, stop_process

_WIRE_PATHS = {
    "inprocess": "in-process read",
    "grpc": "gRPC GetPatch",
    "flight": "Arrow Flight DoGet",
    "raw_tcp": "raw TCP, column bytes only",
}


def wire_comparison(args: argparse.Namespace, store_path: Path, query: PatchQuery) -> dict[str, Any]:
    """One patch read `--wire-repeats` times each way, the ways interleaved; times, ratios, equality.

    Beside the wall time of each read, the CPU time it costs the reader and the sending process (Linux;
    means over the repeats), which a busy machine disturbs less.
    """
    from priormap_client import MapTileClient
    from priormap_client.flight import FlightPatchClient
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    logs = Path(args.workdir)
    with contextlib.ExitStack() as stack:
        service = MapTileService(MapStore(str(store_path), create=False), cache_bytes=8 << 30)
        stack.callback(service.close)
        reference = service.get_patch(query)
        flight_port = free_port()
        proc, target = start_service(
            store_path, 8 << 30, logs / "bench-wire.log", flight_port, args.chunk_bytes
        )
        stack.callback(stop_process, proc)
        sender = _RawTcpSender(reference, logs / "wire-patch.bin")
        stack.callback(sender.close)
        grpc_client = stack.enter_context(MapTileClient(target, timeout_s=120))
        flight_client = stack.enter_context(
            FlightPatchClient(f"grpc+tcp://127.0.0.1:{flight_port}", timeout_s=120)
        )
        reads: dict[str, tuple[Any, int | None]] = {
            "inprocess": (lambda: service.get_patch(query), None),
            "grpc": (lambda: grpc_client.get_patch(query), proc.pid),
            "flight": (lambda: flight_client.get_patch(query), proc.pid),
            "raw_tcp": (sender.receive, sender.proc.pid),
        }
        equal = {name: _same_patch(reads[name][0](), reference) for name in ("grpc", "flight")}
        sender.receive()  # connection set-up of the last path
        times: dict[str, list[float]] = {name: [] for name in reads}
        cpu = {name: [0.0, 0.0] for name in reads}  # reader, sender: seconds in all
        for _ in range(args.wire_repeats):
            for name, (read, pid) in reads.items():
                here, there = time.process_time(), _process_cpu_s(pid)
                start = time.perf_counter()
                read()
                times[name].append(time.perf_counter() - start)
                cpu[name][0] += time.process_time() - here
                cpu[name][1] += _process_cpu_s(pid) - there
    stats = {name: latency_stats(samples) for name, samples in times.items()}
    for name, (reader, sending) in cpu.items():
        stats[name]["cpu_reader_ms"] = reader / args.wire_repeats * 1e3
        stats[name]["cpu_sender_ms"] = sending / args.wire_repeats * 1e3
    base, floor = stats["inprocess"]["p50_ms"], stats["raw_tcp"]["p50_ms"]
    out = {
        "bytes": reference.nbytes,
        "points": reference.point_count,
        "repeats": args.wire_repeats,
        "paths": stats,
        "ratio_to_inprocess": {name: st["p50_ms"] / base for name, st in stats.items()},
        "ratio_to_raw_tcp": {name: st["p50_ms"] / floor for name, st in stats.items()},
        "equal_to_inprocess": equal,
    }
    log(
        "wire: "
        + ", ".join(
            f"{name} {st['p50_ms']:.0f} ms ({out['ratio_to_inprocess'][name]:.2f}x)"
            for name, st in stats.items()
        )
    )
    return out


def _process_cpu_s(pid: int | None) -> float:
    """User and system CPU seconds of a process so far (Linux /proc; 0 where it cannot be read)."""
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _same_patch(got: Patch, want: Patch) -> bool:
    """Exact equality of two patches: columns (dtype, shape, every value) and what the header says."""
    same_columns = got.columns.keys() == want.columns.keys() and all(
        got.columns[n].dtype == a.dtype and np.array_equal(got.columns[n], a) for n, a in want.columns.items()
    )

    def described(patch: Patch) -> tuple[Any, ...]:
        layers = [
            (
                p.layer.layer_id,
                p.layer.traversal_id,
                p.layer.tile,
                p.layer.covers,
                p.row_offset,
                p.point_count,
            )
            for p in patch.layers
        ]
        return (layers, patch.merged, patch.excluded_traversal_ids, patch.tiles_considered)

    return bool(same_columns and described(got) == described(want))


class _RawTcpSender:
    """The floor of any transport: a process that writes a patch's column bytes to each connection.

    No framing, no encoding: `sendall` of the bytes as they lie in memory; the receiver reads them with
    `recv_into` straight into new column arrays of the known shapes.
    """

    def __init__(self, patch: Patch, path: Path) -> None:
        self.columns = {name: (a.dtype, a.shape) for name, a in patch.columns.items()}
        with open(path, "wb") as f:
            for array in patch.columns.values():
                f.write(np.ascontiguousarray(array).data)
        code = (
            "import sys; from priormap_apps.bench.maptile_wire import serve_raw_tcp; "
            "serve_raw_tcp(sys.argv[1])"
        )
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().decode()
        path.unlink(missing_ok=True)  # the sender holds the bytes in memory now
        if not line.startswith("port "):
            self.close()
            raise RuntimeError("the raw TCP sender did not start")
        self.port = int(line.split()[1])

    def receive(self) -> dict[str, NDArrayAny]:
        """One patch's columns, read from a new connection."""
        import socket

        out = {name: np.empty(shape, dtype) for name, (dtype, shape) in self.columns.items()}
        with socket.create_connection(("127.0.0.1", self.port)) as conn:
            conn.sendall(b"\x01")
            for array in out.values():
                view, got = array.reshape(-1).view(np.uint8).data, 0
                while got < len(view):
                    n = conn.recv_into(view[got:])
                    if n == 0:
                        raise RuntimeError("the raw TCP sender closed early")
                    got += n
        return out

    def close(self) -> None:
        """Stop the sender process."""
        stop_process(self.proc)


def serve_raw_tcp(path: str) -> None:
    """The raw sender's process: print `port N`, then send the file's bytes to every connection."""
    import socket

    data = Path(path).read_bytes()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        print(f"port {server.getsockname()[1]}", flush=True)
        while True:
            conn, _ = server.accept()
            with conn, contextlib.suppress(OSError):  # a reader that went away
                if conn.recv(1):
                    conn.sendall(data)


def wire_table(wire: dict[str, Any]) -> list[str]:
    """The lines of the wire study in the printed table."""
    lines = [
        f"wire: one patch of {wire['bytes'] / 1e6:.1f} MB ({wire['points']} points), read {wire['repeats']} "
        "times each way, interleaved:",
        f"  {'path':<28} {'p50 ms':>8} {'p99 ms':>8} {'x in-process':>13} {'x raw TCP':>10} "
        f"{'CPU ms reader+sender':>21}",
    ]
    for name, label in _WIRE_PATHS.items():
        st = wire["paths"][name]
        lines.append(
            f"  {label:<28} {st['p50_ms']:>8.1f} {st['p99_ms']:>8.1f} "
            f"{wire['ratio_to_inprocess'][name]:>12.2f}x {wire['ratio_to_raw_tcp'][name]:>9.2f}x "
            f"{st['cpu_reader_ms']:>12.0f} + {st['cpu_sender_ms']:<6.0f}"
        )
    lines.append(
        "  equal to the in-process patch: "
        + ", ".join(f"{_WIRE_PATHS[k]} {'yes' if v else 'NO'}" for k, v in wire["equal_to_inprocess"].items())
    )
    return lines
