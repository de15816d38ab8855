"""The perception service's inference token, on both transports of a real process: no token or a wrong
one is refused with the same class (gRPC PERMISSION_DENIED, HTTP 401) before any work; health stays open."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import torch

from priormap.errors import PermissionDenied
from priormap_client.perception import PerceptionClient
from tests.services.perception.serving.frames import _frame, rest_body
from tests.support.procs import PerceptionProcess, free_port, start_perception, stop_process

TOKEN = "inference-secret"


@pytest.fixture(scope="module")
def perception(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PerceptionProcess]:
    from priormap_perception.model.model import PerceptionModel
    from priormap_perception.model.presets import preset
    from priormap_perception.train.checkpoint import save_checkpoint

    root: Path = tmp_path_factory.mktemp("perception-tokens")
    torch.manual_seed(0)
    checkpoint = save_checkpoint(root / "tiny.pt", PerceptionModel(preset("tiny")))
    # No map-tile service listens there: the service runs camera-only, which is all a token check needs.
    absent = f"127.0.0.1:{free_port()}"
    env = {"PRIORMAP_PERCEPTION_TOKEN": TOKEN, "PRIORMAP_PERCEPTION_MAPTILE_TIMEOUT_S": "1"}
    process = start_perception(checkpoint, absent, root, env=env)
    try:
        yield process
    finally:
        stop_process(process.proc)


def test_grpc_inference_needs_the_token(perception: PerceptionProcess) -> None:
    frame = _frame(1)
    for token in ("", "wrong"):
        with PerceptionClient(perception.grpc_target, token=token) as client:
            with pytest.raises(PermissionDenied, match="inference token"):
                client.perceive(frame, timeout_s=60)
            with pytest.raises(PermissionDenied, match="inference token"):
                list(client.stream([frame], timeout_s=60))
    with PerceptionClient(perception.grpc_target, token=TOKEN) as client:
        answer = client.perceive(frame, timeout_s=120)
    assert answer.prior_used is False  # camera-only: no map-tile service


def test_rest_inference_needs_the_token_and_health_does_not(perception: PerceptionProcess) -> None:
    body = rest_body(_frame(2))
    with httpx.Client(base_url=perception.http_base, timeout=120) as http:
        assert http.get("/healthz").status_code == 200
        for headers in ({}, {"authorization": "Bearer wrong"}):
            refused = http.post("/v1/perceive", json=body, headers=headers)
            assert refused.status_code == 401, refused.text
            assert refused.json()["field"] == "authorization"
        ok = http.post("/v1/perceive", json=body, headers={"authorization": f"Bearer {TOKEN}"})
        assert ok.status_code == 200, ok.text
