"""Box anchors: k-means on clustered centres, the fallback, anchors of the real fixture log, checkpoints."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from priormap.data.av2_reader import AV2Reader
from priormap.data.splits import build_index
from priormap_apps.cli.main import main
from priormap_perception.model.anchors import (
    COS_YAW,
    SIN_YAW,
    VX,
    VZ,
    H,
    W,
    box_anchors_from_centres,
    default_box_anchors,
    kmeans,
)
from priormap_perception.model.config import DetectionHeadConfig
from priormap_perception.model.model import PerceptionModel
from priormap_perception.model.presets import preset
from priormap_perception.train.anchors import training_box_anchors, training_box_centres
from priormap_perception.train.checkpoint import load_model, read_checkpoint, save_checkpoint
from tests.core.data.av2_fixture import FIXTURE_ROOT, FIXTURE_SPLIT, make_log_copy


def clustered(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(6, 3) cluster centres at least 10 m apart and (600, 3) points spread 0.5 m around them."""
    rng = np.random.default_rng(seed)
    centres = np.array(
        [
            [-30.0, 0.0, 0.0],
            [-10.0, 20.0, 1.0],
            [0.0, -25.0, 0.0],
            [15.0, 5.0, 2.0],
            [35.0, -20.0, 0.5],
            [25.0, 30.0, 1.0],
        ]
    )
    points = np.concatenate([c + rng.normal(0.0, 0.5, (100, 3)) for c in centres])
    return centres, points[rng.permutation(len(points))]


def test_kmeans_recovers_separated_clusters() -> None:
    centres, points = clustered()
    found = kmeans(points, 6, seed=3)
    # each true centre has exactly one found centre within 0.3 m (the mean of 100 points is ~0.05 m off)
    dist = np.linalg.norm(centres[:, None] - found[None], axis=-1)  # (6, 6)
    assert sorted(dist.argmin(1).tolist()) == list(range(6))
    assert dist.min(1).max() < 0.3
    np.testing.assert_array_equal(found, kmeans(points, 6, seed=3))


def test_kmeans_puts_a_centre_on_each_distinct_point_and_rejects_a_bad_k() -> None:
    # 5 distinct points (one repeated), k = 5: each distinct point must become a centre
    points = np.array([[0.0, 0.0], [0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0], [5.0, 5.0]])
    found = kmeans(points, 5, seed=0)
    assert sorted(map(tuple, found.round(6).tolist())) == sorted(
        map(tuple, np.unique(points, axis=0).tolist())
    )
    with pytest.raises(ValueError, match="k-means"):
        kmeans(points, 7)


def test_box_anchors_have_sparsedrive_defaults_and_ignore_far_boxes() -> None:
    centres, points = clustered()
    far = np.array([[80.0, 0.0, 0.0]] * 50)  # beyond a 50 m range: no anchor may go there
    anchors = box_anchors_from_centres(np.concatenate([points, far]), 6, range_m=50.0)
    assert anchors.shape == (6, 11) and anchors.dtype == np.float32
    assert np.linalg.norm(centres[:, None] - anchors[None, :, :3], axis=-1).min(1).max() < 0.3
    np.testing.assert_array_equal(anchors[:, W : H + 1], 1.0)
    np.testing.assert_array_equal(anchors[:, SIN_YAW], 1.0)
    np.testing.assert_array_equal(anchors[:, COS_YAW], 0.0)
    np.testing.assert_array_equal(anchors[:, VX : VZ + 1], 0.0)


def test_box_anchors_fall_back_to_defaults_with_few_boxes(caplog: pytest.LogCaptureFixture) -> None:
    few = np.array([[5.0, 1.0, 0.5], [5.0, 1.0, 0.5], [-12.0, 3.0, 0.7]])
    with caplog.at_level(logging.WARNING):
        anchors = box_anchors_from_centres(few, 10, range_m=50.0)
    assert anchors.shape == (10, 11)
    np.testing.assert_allclose(anchors[:2, :3], np.unique(few, axis=0))
    np.testing.assert_array_equal(anchors[2:], default_box_anchors(8, 50.0))
    assert "2 distinct box centres" in caplog.text and "8 default" in caplog.text
    with caplog.at_level(logging.WARNING):
        none = box_anchors_from_centres(np.zeros((0, 3)), 4, range_m=50.0)
    np.testing.assert_array_equal(none, default_box_anchors(4, 50.0))


# One sweep of the fixture log holds 24 boxes within 50 m: 16 anchors are k-means, tiny's 32 the fallback.
FIXTURE_ANCHORS = 16


def fixture_anchors() -> tuple[torch.Tensor, np.ndarray, DetectionHeadConfig]:
    keys = build_index(AV2Reader(FIXTURE_ROOT, FIXTURE_SPLIT), interval=5)
    config = dataclasses.replace(preset("tiny").detection, num_anchors=FIXTURE_ANCHORS)
    centres = training_box_centres(FIXTURE_ROOT, FIXTURE_SPLIT, keys)
    return training_box_anchors(FIXTURE_ROOT, FIXTURE_SPLIT, keys, config), centres, config


def test_anchors_of_the_fixture_log_lie_within_the_detection_range(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        anchors, centres, config = fixture_anchors()
    assert "default" not in caplog.text  # the k-means branch, not the fallback
    near = centres[np.linalg.norm(centres[:, :2], axis=1) < config.range_m]
    assert anchors.shape == (FIXTURE_ANCHORS, 11) and anchors.dtype == torch.float32
    xyz = anchors[:, :3].double().numpy()
    assert np.linalg.norm(xyz[:, :2], axis=1).max() < config.range_m
    # cluster means lie inside the box of the in-range centres, and differ from the spiral defaults
    assert np.all(xyz >= near.min(0) - 1e-6) and np.all(xyz <= near.max(0) + 1e-6)
    spiral = torch.from_numpy(default_box_anchors(config.num_anchors, config.range_m))
    assert not torch.allclose(anchors, spiral)


def test_checkpoint_keeps_the_kmeans_anchors(tmp_path: Path) -> None:
    anchors, _, detection = fixture_anchors()
    config = dataclasses.replace(preset("tiny:no-prior"), detection=detection)
    save_checkpoint(tmp_path / "model.pt", PerceptionModel(config, box_anchors=anchors))
    loaded = load_model(tmp_path / "model.pt")
    assert torch.equal(loaded.detection.anchors.detach(), anchors)
    assert not torch.equal(PerceptionModel(config).detection.anchors.detach(), anchors)


@pytest.mark.parametrize("choice", ["kmeans", "default"])
def test_train_cli_anchor_option(tmp_path: Path, choice: str) -> None:
    """With lr 0 the trained checkpoint holds exactly the anchors the run started from.

    Three annotated sweeps give more distinct centres in range than tiny's 32 anchors (k-means proper).
    """
    root = make_log_copy(tmp_path / "data", extra_sweeps=2)
    args = ["train", "--config", "tiny:no-prior", "--data", str(root), "--interval", "1"]
    args += ["--num-workers", "0", "--steps", "1", "--lr", "0", "--no-progress", "--anchors", choice]
    assert main([*args, "--out", str(tmp_path / "run")]) == 0
    saved = read_checkpoint(tmp_path / "run" / "last.pt")["model"]["detection.anchors"]
    config = preset("tiny").detection
    if choice == "kmeans":
        keys = build_index(AV2Reader(root, "train"), interval=1)
        centres = training_box_centres(root, "train", keys)
        assert len(np.unique(centres[np.linalg.norm(centres[:, :2], axis=1) < 50.0], axis=0)) > 32
        expected = training_box_anchors(root, "train", keys, config)
    else:
        expected = torch.from_numpy(default_box_anchors(config.num_anchors, config.range_m))
    assert torch.equal(saved, expected)
