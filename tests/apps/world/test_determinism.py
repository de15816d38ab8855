"""Same seed, same bytes; another seed, another world. Plus depth/semantic/world.json contract checks."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from priormap.errors import InvalidArgument
from priormap_apps.cli.main import main
from priormap_apps.world.city import build_city
from priormap_apps.world.generate import WorldConfig, generate_world, logs_sharing_streets, plan_logs
from priormap_apps.world.scene import CLASS_NAMES


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_bytes(tiny_world: Path, tiny_config: WorldConfig, tmp_path: Path) -> None:
    again = tmp_path / "again"
    generate_world(tiny_config, again, workers=2)  # the number of workers must not matter either
    a, b = _files(tiny_world), _files(again)
    assert a.keys() == b.keys()
    differing = [k for k in a if a[k] != b[k]]
    assert differing == []
    assert any(k.endswith(".jpg") for k in a) and any(k.endswith(".feather") for k in a)


def test_a_world_written_in_part_holds_the_same_bytes_for_its_logs(
    tiny_world: Path, tiny_config: WorldConfig, tmp_path: Path
) -> None:
    part = tmp_path / "part"
    desc = generate_world(tiny_config, part, only_logs=[1])
    (kept,) = desc["logs"]
    assert desc["written_logs"] == [1]
    whole = json.loads((tiny_world / "world.json").read_text())
    assert kept == whole["logs"][1] and kept["split"] == "val"
    prefix = f"{kept['split']}/{kept['log_id']}/"
    a = {k: v for k, v in _files(tiny_world).items() if k.startswith(prefix)}
    b = {k: v for k, v in _files(part).items() if k != "world.json"}
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    with pytest.raises(InvalidArgument):
        generate_world(tiny_config, tmp_path / "bad", only_logs=[2])


def test_the_logs_sharing_a_drive_s_streets_are_train_logs_that_drove_them(tiny_config: WorldConfig) -> None:
    cfg = dataclasses.replace(tiny_config, num_logs=4, val_logs=1)
    # every log after the first starts on a street an earlier log drove, so log 3 shares one at least
    chosen = logs_sharing_streets(cfg, 3, 3)
    assert chosen and set(chosen) <= {0, 1, 2} and len(set(chosen)) == len(chosen)
    assert logs_sharing_streets(cfg, 3, 1) == chosen[:1]
    with pytest.raises(InvalidArgument):
        logs_sharing_streets(cfg, 4, 1)


@pytest.mark.parametrize("seed", [0, 1, 11])
def test_every_held_out_drive_runs_where_train_drives_ran(seed: int) -> None:
    # the ablation's 16-log world: before, log 12 of seed 0 drove 72 m (median) from any train pose, on
    # streets the prior map (built from the train logs) never saw
    cfg = WorldConfig(seed=seed, num_logs=16, num_frames=60, width_px=64, val_logs=4)
    plans = plan_logs(build_city(cfg.city, cfg.seed), cfg)
    train_xy = np.concatenate([p.ego.xy_m for p in plans if p.split == "train"])
    for plan in (p for p in plans if p.split == "val"):
        gap_m = np.linalg.norm(plan.ego.xy_m[:, None] - train_xy[None], axis=-1).min(axis=1)
        # a lane or two to the side (3.5 m each); a faster drive runs on a few metres past the train drive
        assert np.median(gap_m) < 4.0 and gap_m.max() < 15.0, (plan.index, float(gap_m.max()))


def test_held_out_drives_leave_the_train_drives_as_they_were(tiny_config: WorldConfig) -> None:
    cfg = dataclasses.replace(tiny_config, num_logs=6, val_logs=2)
    city = build_city(cfg.city, cfg.seed)
    with_val = plan_logs(city, cfg)
    all_train = plan_logs(city, dataclasses.replace(cfg, val_logs=0))
    for a, b in zip(with_val[:4], all_train[:4], strict=True):
        assert a.log_id == b.log_id and np.array_equal(a.ego.xy_m, b.ego.xy_m)


def test_different_seed_gives_a_different_world(
    tiny_world: Path, tiny_config: WorldConfig, tmp_path: Path
) -> None:
    other = tmp_path / "other"
    cfg = dataclasses.replace(tiny_config, seed=tiny_config.seed + 1)
    generate_world(cfg, other)
    a = json.loads((tiny_world / "world.json").read_text())
    b = json.loads((other / "world.json").read_text())
    assert a["logs"][0]["log_id"] != b["logs"][0]["log_id"]
    map_a = next(tiny_world.rglob("log_map_archive_*.json")).read_bytes()
    map_b = next(other.rglob("log_map_archive_*.json")).read_bytes()
    assert map_a != map_b


def test_world_json_and_extras_contract(tiny_world: Path, tiny_config: WorldConfig) -> None:
    desc = json.loads((tiny_world / "world.json").read_text())
    assert desc["seed"] == tiny_config.seed and desc["city_name"] == "SYN"
    assert desc["classes"] == {str(k): v for k, v in CLASS_NAMES.items()}
    starts = [log["start_timestamp_ns"] for log in desc["logs"]]
    assert starts[1] - starts[0] >= 3 * 3600 * 10**9  # traversals hours apart
    log = desc["logs"][0]
    log_dir = tiny_world / log["split"] / log["log_id"]
    ts = log["start_timestamp_ns"]
    for cam in ("ring_front_center", "ring_side_left"):
        img = np.asarray(Image.open(log_dir / "sensors" / "cameras" / cam / f"{ts}.jpg"))
        depth = np.asarray(Image.open(log_dir / "synthetic" / "depth" / cam / f"{ts}.png"))
        sem = np.asarray(Image.open(log_dir / "synthetic" / "semantic" / cam / f"{ts}.png"))
        assert depth.dtype == np.uint16 and sem.dtype == np.uint8
        assert depth.shape == sem.shape == img.shape[:2]
        assert set(np.unique(sem)) <= set(CLASS_NAMES)
        # Sky has no depth; road in the lower image half is near (camera 1.4 m above the ground).
        assert np.all(depth[sem == 0] == 0)
        road = (sem == 1) & (depth > 0)
        assert road.any() and np.median(depth[road]) < 40_000
        assert img.std() > 10  # textured, not flat colour


def test_revisits_share_streets(tiny_world: Path) -> None:
    desc = json.loads((tiny_world / "world.json").read_text())
    edges = []
    for log in desc["logs"]:
        nodes = [tuple(n) for n in log["route_nodes"]]
        edges.append({frozenset(e) for e in itertools.pairwise(nodes)})
    assert edges[0] & edges[1]


def test_bad_input_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(InvalidArgument, match="val_logs"):
        WorldConfig(num_logs=2, val_logs=3)
    code = main(["world", "generate", "--out", str(tmp_path / "x"), "--num-logs", "0"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "logs" in err[0]
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("mine")
    assert (
        main(["world", "generate", "--out", str(tmp_path / "busy"), "--frames", "1", "--num-logs", "1"]) == 2
    )
    assert (tmp_path / "busy" / "keep.txt").exists()
    assert main(["world", "show", "--world", str(tmp_path), "--out", str(tmp_path / "a.png")]) == 2


def test_show_writes_pictures(tiny_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "bev.png"
    assert (
        main(["world", "show", "--world", str(tiny_world), "--out", str(out), "--log", "1", "--frame", "2"])
        == 0
    )
    assert Image.open(out).size[0] > 300
    mosaic = Image.open(tmp_path / "bev_cameras.png")
    assert mosaic.size[0] > 7 * 48
    assert main(["world", "show", "--world", str(tiny_world), "--out", str(out), "--frame", "99"]) == 2


def test_bench_reports_images_per_second(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from priormap_apps.bench import world as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--num-logs", "1", "--frames", "2", "--width", "32", "--workers", "1"])
    assert bench.run(args) == 0
    result = json.loads(capsys.readouterr().out.splitlines()[0])
    assert result["images"] == 14 and result["images_per_s"] > 0
