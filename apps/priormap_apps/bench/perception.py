"""`priormap bench model`: inference latency and peak memory of a model preset on random inputs.

For each prior size (`--prior-points`, ascending) prints one JSON object, then a table of all: the whole
frame, and the map encoder's voxeliser and sparse net alone, so that the prior's share of a frame is
seen as it grows. CPU peak memory is the process's peak RSS after that size's passes (weights included;
the sizes run in ascending order, so each row is the peak up to it); CUDA peak memory is
`torch.cuda.max_memory_allocated` of that size's passes.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from priormap_perception.model.config import ModelConfig
    from priormap_perception.model.model import ModelInputs, PerceptionModel


MAX_PRIOR_POINTS = 20_000_000
"""More prior points than a 50 m patch of the map holds at 0.2 m voxels with room to spare."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of the benchmark."""
    parser.add_argument(
        "--config", default="tiny", help="preset (paper, paper-16, tiny[:no-prior|:geometry])"
    )
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--dtype", choices=("fp32", "bf16", "fp16"), default="fp32", help="autocast dtype")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument(
        "--prior-points",
        type=int,
        nargs="+",
        default=[50_000],
        help="points in the random prior patch; several sizes run one after another",
    )
    parser.add_argument(
        "--threads", type=int, default=0, help="torch intra-op threads (0: half the CPUs this process has)"
    )


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; returns 0."""
    import torch

    from priormap.cpus import compute_threads
    from priormap.errors import InvalidArgument
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset

    if any(n < 0 or n > MAX_PRIOR_POINTS for n in args.prior_points):
        raise InvalidArgument("prior_points", f"sizes must be in [0, {MAX_PRIOR_POINTS}]")
    if args.iterations < 1 or args.warmup < 0 or args.batch_size < 1:
        raise InvalidArgument("iterations", "needs --iterations >= 1, --warmup >= 0 and --batch-size >= 1")
    torch.set_num_threads(compute_threads(args.threads))
    device = torch.device(args.device)
    config = preset(args.config)
    torch.manual_seed(0)
    model = PerceptionModel(config).to(device).eval()
    dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[args.dtype]
    sizes = sorted(set(args.prior_points)) if config.map_encoder is not None else [0]
    rows = [_one_size(model, config, args, device, dtype, n) for n in sizes]
    for row in rows:
        print(json.dumps(row))  # the command's output
    columns = (
        "prior_points",
        "voxels",
        "voxelise_ms",
        "map_encoder_ms",
        "latency_ms_median",
        "peak_memory_mb",
    )
    params = rows[0]["parameters"]
    print(f"{config.name} on {device} ({args.dtype}, batch {args.batch_size}, {params} parameters)")
    print(" | ".join(columns))  # the command's output
    for row in rows:
        print(" | ".join(str(row[c]) for c in columns))
    goal = linear_voxeliser_goal(rows)
    if goal is not None:
        print(goal)
    return 0


LINEAR_GOAL_X = 1.5
"""The voxeliser's cost per point at the largest prior may be at most this many times that at the smallest."""


def linear_voxeliser_goal(rows: list[dict[str, Any]]) -> str | None:
    """The line saying whether the voxeliser scales linearly over the sizes run (None: fewer than two)."""
    sized = [r for r in rows if r["prior_points"] > 0 and r["voxelise_ms"] > 0]
    if len(sized) < 2:
        return None
    small, large = sized[0], sized[-1]
    per_point = [r["voxelise_ms"] / r["prior_points"] for r in (small, large)]
    ratio = per_point[1] / per_point[0]
    verdict = "met" if ratio <= LINEAR_GOAL_X else "NOT met"
    return (
        f"voxeliser per point at {large['prior_points']} / at {small['prior_points']} points: {ratio:.2f}x "
        f"(goal <= {LINEAR_GOAL_X:g}x, linear): {verdict}"
    )


def _one_size(
    model: PerceptionModel,
    config: ModelConfig,
    args: argparse.Namespace,
    device: torch.device,
    dtype: torch.dtype | None,
    prior_points: int,
) -> dict[str, Any]:
    """Time the model, and its map encoder alone, on a random frame with `prior_points` prior points."""
    b = args.batch_size
    inputs = _random_inputs(config, b, prior_points, device)
    times, peak_mb, rss_before = _time_model(model, inputs, device, dtype, args.warmup, args.iterations)
    voxelise_ms = encoder_ms = 0.0
    voxels = 0
    if model.map_encoder is not None and inputs.prior_points is not None and inputs.prior_mask is not None:
        voxelise_ms, encoder_ms, voxels = _time_map_encoder(model, inputs, device, args.iterations)
    median = times[len(times) // 2]
    return {
        "config": config.name,
        "device": str(device),
        "dtype": args.dtype,
        "batch_size": b,
        "image_hw": list(config.image_hw),
        "cameras": config.num_cameras,
        "prior_points": prior_points if inputs.prior_points is not None else 0,
        "voxels": voxels,
        "parameters": sum(p.numel() for p in model.parameters()),
        "latency_ms_median": round(median * 1e3, 2),
        "latency_ms_min": round(times[0] * 1e3, 2),
        "voxelise_ms": round(voxelise_ms, 2),
        "map_encoder_ms": round(encoder_ms, 2),
        "frames_per_s": round(b / median, 3),
        "peak_memory_mb": round(peak_mb, 1),
        "rss_growth_mb": round((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024, 1),
    }


def _time_map_encoder(
    model: PerceptionModel, inputs: ModelInputs, device: torch.device, iterations: int
) -> tuple[float, float, int]:
    """Median ms of the voxeliser and of the whole map encoder (voxeliser included), and the voxels."""
    import torch

    encoder = model.map_encoder
    assert encoder is not None and inputs.prior_points is not None and inputs.prior_mask is not None
    b = inputs.images.shape[0]

    def timed(fn: Any) -> float:
        runs = []
        for _ in range(max(1, iterations)):
            start = time.perf_counter()
            with torch.no_grad():
                fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            runs.append(time.perf_counter() - start)
        return sorted(runs)[len(runs) // 2] * 1e3

    voxels = encoder.voxelizer(inputs.prior_points, inputs.prior_mask)
    voxelise = timed(lambda: encoder.voxelizer(inputs.prior_points, inputs.prior_mask))
    whole = timed(lambda: encoder(inputs.prior_points, inputs.prior_mask, b))
    return voxelise, whole, int(voxels.coords.shape[0])


def _random_inputs(config: ModelConfig, b: int, prior_points: int, device: torch.device) -> ModelInputs:
    """A batch of random images from a ring of cameras, with a random prior patch if the model takes one."""
    import torch

    from priormap_perception.model.heads.detection import FrameContext
    from priormap_perception.model.model import ModelInputs
    from priormap_perception.prior import PriorLayout

    n = config.num_cameras
    h, w = config.image_hw
    k = torch.tensor([[w / 2, 0.0, w / 2], [0.0, w / 2, h / 2], [0.0, 0.0, 1.0]], device=device)
    ego_T_cam = torch.eye(4, device=device).repeat(b, n, 1, 1)  # frame name
    optical = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], device=device)
    for i in range(n):
        a = torch.tensor(2 * torch.pi * i / n)
        rz = torch.tensor([[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]], device=device)
        ego_T_cam[:, i, :3, :3] = rz @ optical
        ego_T_cam[:, i, 2, 3] = 1.5
    prior = mask = None
    if config.map_encoder is not None:  # drawn before the images: the seeded draws keep their order
        width = PriorLayout.of(config.map_encoder).width
        prior = torch.rand(b, prior_points, width, device=device)
        prior[..., :2] = prior[..., :2] * 100 - 50
        prior[..., 2] = prior[..., 2] * 4 - 1
        mask = torch.ones(b, prior_points, dtype=torch.bool, device=device)
    frame = FrameContext(
        torch.zeros(b, dtype=torch.int64, device=device),
        torch.eye(4, dtype=torch.float64, device=device).repeat(b, 1, 1),
        torch.eye(4, device=device).repeat(b, 1, 1),
        torch.zeros(b, dtype=torch.bool, device=device),
    )
    return ModelInputs(
        torch.randint(0, 256, (b, n, 3, h, w), dtype=torch.uint8, device=device),
        k.expand(b, n, 3, 3),
        ego_T_cam,
        prior,
        mask,
        frame,
    )


def _time_model(
    model: PerceptionModel,
    inputs: ModelInputs,
    device: torch.device,
    dtype: torch.dtype | None,
    warmup: int,
    iterations: int,
) -> tuple[list[float], float, int]:
    """Sorted seconds of each timed pass, the peak memory in MiB, and the peak RSS (KiB) before warm-up."""
    import torch

    def once() -> None:
        with (
            torch.no_grad(),
            torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None),
        ):
            model(inputs)
        if device.type == "cuda":
            torch.cuda.synchronize()

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for _ in range(warmup):
        once()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(iterations):
        start = time.perf_counter()
        once()
        times.append(time.perf_counter() - start)
    times.sort()
    if device.type == "cuda":
        peak_mb = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # ru_maxrss is in KiB on Linux
    return times, peak_mb, rss_before


def main() -> int:
    """Standalone entry point (`python -m priormap_apps.bench.perception`)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
