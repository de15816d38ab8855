"""The localisation probe: painted frames match the cameras, the report is computed, the CLI writes it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from priormap.errors import InvalidArgument
from priormap_apps.cli.main import main
from priormap_apps.probes.boxes import (
    COLUMNS,
    VEHICLE,
    ProbeConfig,
    ProbeReport,
    _errors,
    probe_batch,
    run_probe,
)
from priormap_perception.model.deform import Cameras, project_to_images
from priormap_perception.model.model import PerceptionModel
from priormap_perception.model.presets import preset
from priormap_perception.train.checkpoint import load_model


def test_silhouettes_sit_where_the_model_projects_the_boxes() -> None:
    """Every box centre the model's projection puts inside an image lands on white; the rest is black."""
    config = preset("tiny:no-prior")
    batch = probe_batch(
        config, ProbeConfig(batch_size=3, boxes_per_frame=5), torch.Generator().manual_seed(3), 0
    )
    assert batch.images.shape == (3, config.num_cameras, 3, *config.image_hw)
    assert bool((batch.box_labels == VEHICLE).all()) and not batch.polyline_mask.any()
    cameras = Cameras(batch.intrinsics, batch.ego_T_cam, config.image_hw)
    uv, valid = project_to_images(batch.box_center_m[:, :, None], cameras)  # (B, M, N, 1, 2)
    h, w = config.image_hw
    hits = 0
    for b, m, n in torch.nonzero(valid[..., 0]).tolist():
        u, v = (uv[b, m, n, 0] * torch.tensor([w, h])).long().tolist()
        assert int(batch.images[b, n, 0, v, u]) == 255, (b, m, n)
        assert float(batch.depth[b, n, v, u]) > 0
        hits += 1
    assert hits >= 10
    white = batch.images[:, :, 0] == 255
    assert 0.0 < float(white.float().mean()) < 0.5  # silhouettes, not a white frame
    assert bool((batch.images[~white[:, :, None].expand_as(batch.images)] == 0).all())


def test_errors_split_the_xy_error_along_and_across_the_line_of_sight() -> None:
    target = torch.zeros(2, 10)
    target[0, :2] = torch.tensor([10.0, 0.0])  # straight ahead
    target[1, :2] = torch.tensor([0.0, -5.0])  # to the right
    boxes = target.clone()
    boxes[0, :2] += torch.tensor([1.0, 0.5])  # 1 m farther, 0.5 m to the left
    boxes[1, :2] += torch.tensor([2.0, 0.0])  # 2 m forward: across the line of sight
    errors = _errors(boxes, target)
    radial, tangential = COLUMNS.index("radial"), COLUMNS.index("tangential")
    assert errors[0, radial] == pytest.approx(1.0) and errors[0, tangential] == pytest.approx(0.5)
    assert errors[1, radial] == pytest.approx(0.0, abs=1e-6) and errors[1, tangential] == pytest.approx(2.0)


@pytest.mark.timeout(600)
def test_run_probe_reports_every_dimension_and_layer(tmp_path: Path) -> None:
    config = preset("tiny:no-prior")
    probe = ProbeConfig(steps=2, eval_frames=2, boxes_per_frame=3)
    report = run_probe(PerceptionModel(config), probe, tmp_path)
    assert report.steps == 2 and (tmp_path / "metrics.csv").is_file()
    assert len(report.noise_error) == len(COLUMNS)
    assert len(report.layer_errors) == config.detection.decoder.num_layers
    # The noise is uniform in [-2, 2] m on x and y: mean |noise| about 1 m.
    assert 0.6 < report.noise_error[0] < 1.4 and 0.6 < report.noise_error[1] < 1.4
    assert set(report.recall) == {f"score>={t}, within {r} m" for t in ("0", "0.3") for r in ("1", "2")}
    assert all(0.0 <= v <= 1.0 for v in report.recall.values())
    assert math.isfinite(report.reduction("x")) and "| layer 1 |" in report.to_markdown()


def test_probe_arguments_are_checked_and_the_cli_writes_its_report(tmp_path: Path) -> None:
    with pytest.raises(InvalidArgument):
        ProbeConfig(steps=0)
    with pytest.raises(InvalidArgument):
        ProbeConfig(radius_m=(5.0, 2.0))
    out = tmp_path / "probe"
    assert main(["probe", "--steps", "1", "--set", "fpn.unit_scale=maybe", "--out", str(out)]) == 2
    assert not out.exists()  # refused before any work
    assert (
        main(["probe", "--steps", "1", "--boxes", "2", "--set", "fpn.unit_scale=true", "--out", str(out)])
        == 0
    )
    payload = json.loads((out / "probe.json").read_text())
    assert payload["config"] == "tiny:no-prior+fpn.unit_scale=true" and payload["steps"] == 1
    assert load_model(out / "last.pt").config.fpn.unit_scale
    assert len(payload["noise_error"]) == len(COLUMNS)
    assert (out / "probe.md").read_text().startswith("# Localisation probe")
    report = ProbeReport((1.0,) * len(COLUMNS), ((0.5,) * len(COLUMNS),))
    assert report.reduction("tangential") == pytest.approx(0.5)


@pytest.mark.timeout(600)
def test_several_seeds_train_their_own_models_and_are_summarised(tmp_path: Path) -> None:
    out = tmp_path / "probe"
    assert main(["probe", "--steps", "1", "--boxes", "2", "--seed", "0", "0", "--out", str(out)]) == 2
    assert not out.exists()  # refused before any work
    assert main(["probe", "--steps", "1", "--boxes", "2", "--seed", "3", "4", "--out", str(out)]) == 0
    runs = {s: json.loads((out / f"seed-{s}" / "probe.json").read_text()) for s in (3, 4)}
    assert [runs[s]["probe"]["seed"] for s in (3, 4)] == [3, 4]
    assert runs[3]["noise_error"] != runs[4]["noise_error"]  # other frames and noise per seed
    summary = (out / "summary.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in summary.splitlines() if line.startswith("| ")}
    assert {"3", "4", "mean"} <= set(rows)
    tangential = COLUMNS.index("tangential")

    def reduction(run: dict[str, list[object]]) -> float:
        noise, last = run["noise_error"][tangential], run["layer_errors"][-1]
        assert isinstance(noise, float) and isinstance(last, list)
        return 1.0 - float(last[tangential]) / noise

    cells = [float(rows[k].split("|")[5]) for k in ("3", "4", "mean")]  # tangential reduction column
    assert cells[0] == pytest.approx(reduction(runs[3]), abs=0.006)
    assert cells[2] == pytest.approx((cells[0] + cells[1]) / 2, abs=0.011)
