"""`priormap train` under torchrun on CPU (Gloo, two ranks, 127.0.0.1): ranks stay in sync, rank 0 saves."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from priormap.data.splits import SampleKey
from priormap.errors import InvalidArgument
from priormap_perception.train.checkpoint import read_checkpoint
from priormap_perception.train.sampler import StreamBatchSampler
from tests.core.data.av2_fixture import LOG_ID, make_log_copy

WORKER = Path(__file__).with_name("ddp_train_worker.py")
SECOND_LOG_ID = "0c6e62d7-bdfa-3061-8d3d-03b13aa21f68"  # a copy of the fixture log under another id
STEPS = 3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def two_log_dataset(root: Path) -> Path:
    """Two 2-sweep logs, so each of two ranks gets one (`StreamBatchSampler` splits by log)."""
    make_log_copy(root, extra_sweeps=1)
    shutil.copytree(root / "train" / LOG_ID, root / "train" / SECOND_LOG_ID)
    return root


def test_two_rank_training_keeps_ranks_in_sync_and_only_rank_0_saves(tmp_path: Path) -> None:
    root = two_log_dataset(tmp_path / "data")
    report, out = tmp_path / "report", tmp_path / "run"
    report.mkdir()
    train = ["train", "--config", "tiny:no-prior", "--data", str(root), "--interval", "1"]
    train += ["--steps", str(STEPS), "--checkpoint-every", "1", "--warmup-steps", "1", "--lr", "1e-3"]
    train += ["--num-workers", "0", "--no-progress", "--device", "cpu", "--out", str(out)]
    launch = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2"]
    launch += ["--master-addr", "127.0.0.1", "--master-port", str(free_port())]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1"}
    # Rank 1 sees no boxes, so only rank 0 builds denoising queries; the loss normalisers' all-reduces
    # must still pair up (a mismatch hangs until the timeout below).
    env["NO_BOXES_RANK"] = "1"
    done = subprocess.run(
        [*launch, str(WORKER), str(report), *train],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]

    ranks = [torch.load(report / f"rank{r}.pt", weights_only=False) for r in (0, 1)]
    for r, rank in enumerate(ranks):
        assert (rank["rank"], rank["world_size"], rank["ddp"], rank["step"]) == (r, 2, True, STEPS)
    # each rank trained on its own log, so equal weights come from gradient averaging alone
    assert set(ranks[0]["logs"]) != set(ranks[1]["logs"])
    assert {*ranks[0]["logs"], *ranks[1]["logs"]} == {LOG_ID, SECOND_LOG_ID}
    params0, params1 = ranks[0]["params"], ranks[1]["params"]
    assert params0.keys() == params1.keys()
    unequal = [n for n in params0 if not torch.equal(params0[n], params1[n])]
    assert not unequal, unequal[:5]

    # rank 0 alone wrote checkpoints (every step, then at the end), and the last holds the trained weights
    saves = sorted(p.name for p in report.glob("saved-rank*"))
    assert saves == [f"saved-rank0-{i}" for i in range(1, STEPS + 2)]
    checkpoint = read_checkpoint(out / "last.pt")
    assert checkpoint["state"]["step"] == STEPS
    for name, value in params0.items():
        assert torch.equal(checkpoint["model"][name], value), name
    assert "trained 3 steps" in done.stdout


def test_sampler_refuses_more_ranks_than_logs() -> None:
    keys = [SampleKey("train", "log-a", t) for t in range(4)]
    assert len(StreamBatchSampler(keys, 1, rank=0, world_size=1)) == 4
    with pytest.raises(InvalidArgument, match="1 logs cannot be split over 2 ranks"):
        StreamBatchSampler(keys, 1, rank=1, world_size=2)
