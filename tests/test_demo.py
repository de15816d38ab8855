"""The demo's shipped checkpoint: present, the model it claims, and refused when it is another one."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from priormap.errors import InvalidArgument, NotFound
from priormap_apps.demo import DEFAULT_CHECKPOINT, Demo, DemoConfig


def test_the_shipped_checkpoint_is_a_small_geometry_model_for_the_demo_world(tmp_path: Path) -> None:
    demo = Demo(DemoConfig(workdir=tmp_path))
    assert demo.model_checkpoint() == DEFAULT_CHECKPOINT
    shipped = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=True)
    world = demo.world_config()
    assert tuple(shipped["config"]["image_hw"]) == (128, 192) and world.width_px == 192
    assert world.num_logs - world.val_logs <= demo.config.val_log < world.num_logs  # a held-out drive
    assert DEFAULT_CHECKPOINT.stat().st_size < 8 * 2**20  # weights only, small enough for the repo


def test_a_checkpoint_of_another_model_or_none_is_refused(tmp_path: Path) -> None:
    shipped = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=True)
    other = tmp_path / "other.pt"
    torch.save({**shipped, "config": {**shipped["config"], "name": "small:no-prior"}}, other)
    with pytest.raises(InvalidArgument, match="not a small:geometry model"):
        Demo(DemoConfig(workdir=tmp_path, checkpoint=other)).model_checkpoint()
    with pytest.raises(NotFound, match=r"models/README\.md"):
        Demo(DemoConfig(workdir=tmp_path, checkpoint=tmp_path / "absent.pt")).model_checkpoint()


def test_the_report_page_shows_the_table_the_prior_map_the_timings_and_every_plot() -> None:
    from priormap_apps.demo_report import report_page

    table = "\n".join(
        [
            "| run | CDS | det mAP |",
            "|:---|---:|---:|",
            "| prior removed | 0.004 | 0.009 |",
            "| with <prior> | 0.045 | 0.063 |",
        ]
    )
    summary = {
        "table_markdown": table,
        "files": ["bev_a.png", "pr_det.png", "drive.rrd"],
        "prior_jobs": [{"log": "59bc7ed8-aaaa", "voxels": 1200, "layers": 9, "lidar_median_abs_rel": 0.071}],
        "timings_s": {"prior": 314.0, "total": 444.0},
    }
    page = report_page(summary)
    assert page.count("<tr>") == 3 and "<th>run</th>" in page and "with &lt;prior&gt;" in page  # escaped
    assert page.count("<img ") == 2 and 'src="bev_a.png"' in page and "drive.rrd" in page
    assert "59bc7ed8: 1200 voxels in 9 tiles" in page and "median |rel err| vs LiDAR 0.071" in page
    assert "total: 444.0 s" in page
