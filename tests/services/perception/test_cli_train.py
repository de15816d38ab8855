"""`priormap train` end to end on a copy of the real AV2 fixture log (tiny preset, two steps)."""

from __future__ import annotations

import json
from pathlib import Path

from priormap_apps.cli.main import main
from priormap_apps.evaluation.predictions import read_predictions
from priormap_perception.train.checkpoint import load_model
from tests.core.data.av2_fixture import make_log_copy


def test_train_cli_runs_and_resumes(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path / "data", extra_sweeps=2)
    out = tmp_path / "run"
    args = [
        "train",
        "--config",
        "tiny:no-prior",
        "--data",
        str(root),
        "--interval",
        "1",
        "--num-workers",
        "0",
        "--warmup-steps",
        "1",
        "--log-every",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main([*args, "--steps", "2"]) == 0
    assert (out / "last.pt").is_file()
    assert len((out / "metrics.csv").read_text().splitlines()) == 3
    assert main([*args, "--steps", "3", "--resume", "auto"]) == 0
    assert len((out / "metrics.csv").read_text().splitlines()) == 4
    assert main([*args, "--steps", "0"]) == 2


def test_train_cli_image_size_and_settings_are_checked_and_recorded(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path / "data", extra_sweeps=1)
    out = tmp_path / "run"
    args = ["train", "--config", "tiny:no-prior", "--data", str(root), "--interval", "1", "--steps", "1"]
    args += ["--num-workers", "0", "--warmup-steps", "1", "--no-progress", "--out", str(out)]
    assert main([*args, "--image-hw", "100", "96"]) == 2  # not a multiple of 32: refused before training
    assert not (out / "last.pt").exists()
    assert main([*args, "--image-hw", "96", "128", "--set", "fpn.unit_scale=yes"]) == 2  # not a bool
    assert not (out / "last.pt").exists()
    assert main([*args, "--image-hw", "96", "128", "--set", "fpn.unit_scale=true"]) == 0
    model = load_model(out / "last.pt", "cpu")
    assert model.config.image_hw == (96, 128) and model.config.fpn.unit_scale
    assert model.config.name == "tiny:no-prior@96x128+fpn.unit_scale=true"


def test_train_on_chosen_logs_then_predict_and_evaluate(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path / "data", extra_sweeps=2)
    (log_id,) = [p.name for p in (root / "train").iterdir() if p.is_dir()]
    out = tmp_path / "run"
    common = ["--data", str(root), "--split", "train", "--interval", "1"]
    train = ["train", "--config", "tiny:no-prior", *common, "--num-workers", "0", "--warmup-steps", "1"]
    assert main([*train, "--no-progress", "--out", str(out), "--steps", "1", "--logs", log_id]) == 0
    # an unknown log is named, and nothing is trained
    assert (
        main([*train, "--no-progress", "--out", str(tmp_path / "x"), "--steps", "1", "--logs", "nope"]) == 2
    )
    assert not (tmp_path / "x" / "last.pt").exists()

    predictions = tmp_path / "pred"
    predict = ["predict", "--checkpoint", str(out / "last.pt"), *common, "--out", str(predictions)]
    assert main([*predict, "--logs", log_id]) == 0
    meta = (predictions / "meta.json").read_text()
    assert "tiny:no-prior" in meta and '"split": "train"' in meta
    written = sorted(p.name for p in predictions.iterdir())
    # bad input changes nothing: an existing --out, a store for a model without a map encoder
    assert main(predict) == 2
    assert main([*predict, "--force", "--store", str(tmp_path)]) == 2
    assert main([*predict, "--force", "--nms-radius", "-1"]) == 2
    assert main([*predict, "--force", "--quality-power", "nan"]) == 2
    assert main([*predict, "--force", "--max-boxes", "-1"]) == 2
    assert main([*predict, "--force", "--merge-voxel-m", "0.5"]) == 2  # merging needs a prior store
    assert main([*predict, "--force", "--keep-contradicted"]) == 2  # and so does a stale prior
    assert main([*predict, "--force", "--merge-voxel-m", "nan", "--store", str(tmp_path)]) == 2
    assert main([*predict, "--force", "--merge-voxel-m", "0.001", "--store", str(tmp_path)]) == 2
    assert sorted(p.name for p in predictions.iterdir()) == written
    # the decoding settings are recorded with the predictions, and suppression only removes boxes
    thinned = tmp_path / "pred-nms"
    argv = ["predict", "--checkpoint", str(out / "last.pt"), *common, "--out", str(thinned), "--logs", log_id]
    assert main([*argv, "--nms-radius", "2", "--quality-power", "2", "--vote", "1"]) == 0
    decoding = json.loads((thinned / "meta.json").read_text())["config"]["box_decoding"]
    assert decoding == {
        **{"quality_power": 2.0, "nms_radius_m": 2.0, "nms_size_scale": 0.0, "max_boxes": 0},
        **{"fuse_centers": 0.0, "vote": 1.0},
    }
    assert json.loads(meta)["config"]["box_decoding"]["nms_radius_m"] == 0.0
    full, fewer = read_predictions(predictions), read_predictions(thinned)
    assert fewer.sample_ids() == full.sample_ids()
    assert full.detections is not None and fewer.detections is not None
    assert 0 < len(fewer.detections) < len(full.detections)

    assert main(["eval", "--predictions", str(predictions), *common[:4], "--out", str(tmp_path / "ev")]) == 0
    assert (tmp_path / "ev" / "metrics.json").is_file()

    # the sweep: one prediction per decoding, scored side by side, SparseDrive's decoding first
    sweep = tmp_path / "sweep"
    argv = [
        "decode-sweep",
        "--checkpoint",
        str(out / "last.pt"),
        *common,
        "--logs",
        log_id,
        "--out",
        str(sweep),
    ]
    assert main([*argv, "--nms-radius", "2", "2"]) == 2  # a repeated value: refused, nothing written
    assert not sweep.exists()
    assert (
        main([*argv, "--nms-radius", "30", "0", "--quality-power", "1", "0", "--max-boxes", "0", "150"]) == 0
    )
    rows = json.loads((sweep / "decoding.json").read_text())["rows"]
    assert rows[0]["name"] == "power1-radius0-scale0" and len(rows) == 8
    more = next(r for r in rows if r["name"] == "power1-radius0-scale0-boxes150")
    plain = next(r for r in rows if r["name"] == "power1-radius0-scale0")
    thinned = next(r for r in rows if r["name"] == "power1-radius30-scale0")
    assert 0 < thinned["boxes"] < plain["boxes"] < more["boxes"]
    # the plain row is `predict`'s own scoring of the same checkpoint
    eval_plain = json.loads((tmp_path / "ev" / "metrics.json").read_text())["results"][0]["detection"]
    assert plain["mAP"] == eval_plain["mAP"] and plain["CDS"] == eval_plain["CDS"]
    assert (sweep / "decoding.png").stat().st_size > 0 and (sweep / "eval" / "metrics.md").is_file()
    assert "| 1 | 30 | 0 |" in (sweep / "decoding.md").read_text()


def test_a_run_repeats_from_the_config_file_beside_its_checkpoint(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path / "data", extra_sweeps=1)
    args = ["train", "--data", str(root), "--interval", "1", "--steps", "1", "--num-workers", "0"]
    args += ["--warmup-steps", "1", "--no-progress"]
    first, second = tmp_path / "first", tmp_path / "second"
    tuned = ["--config", "tiny:no-prior", "--set", "fpn.unit_scale=true"]
    assert main([*args, *tuned, "--out", str(first)]) == 0
    assert (first / "config.yaml").is_file()
    assert main([*args, "--config", str(first / "config.yaml"), "--out", str(second)]) == 0
    assert load_model(second / "last.pt").config == load_model(first / "last.pt").config
    bad = tmp_path / "bad.yaml"
    bad.write_text("grid: {size: 32, colour: red}\n")
    for config in (str(bad), str(tmp_path / "missing.yaml")):
        assert main([*args, "--config", config, "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x" / "last.pt").exists()


def test_predict_without_temporal_memory_runs_every_sample_alone(tmp_path: Path) -> None:
    root = make_log_copy(tmp_path / "data", extra_sweeps=2)
    out = tmp_path / "run"
    common = ["--data", str(root), "--split", "train"]
    train = ["train", "--config", "tiny:no-prior", *common, "--interval", "1", "--num-workers", "0"]
    assert main([*train, "--warmup-steps", "1", "--no-progress", "--out", str(out), "--steps", "1"]) == 0

    def boxes(interval: int, *flags: str) -> dict[int, list[tuple[float, ...]]]:
        pred = tmp_path / f"pred-{interval}{''.join(flags)}"
        argv = ["predict", "--checkpoint", str(out / "last.pt"), *common, "--out", str(pred)]
        assert main([*argv, "--interval", str(interval), *flags]) == 0
        det = read_predictions(pred).detections
        assert det is not None
        by_ts: dict[int, list[tuple[float, ...]]] = {}
        for row in det.sort_values(["timestamp_ns", "score"]).itertuples():
            by_ts.setdefault(int(row.timestamp_ns), []).append((row.tx_m, row.ty_m, row.score))
        return by_ts

    with_memory, alone = boxes(1), boxes(1, "--no-temporal")
    first, second, third = sorted(with_memory)
    assert alone[first] == with_memory[first]  # the first sample of a log has no memory either way
    assert alone[second] != with_memory[second]  # the memory changes what the model answers
    # alone, the third sample's answer does not depend on the sample run before it (the second or the first)
    assert boxes(2, "--no-temporal")[third] == alone[third]
    assert boxes(2)[third] != with_memory[third]
    meta = json.loads((tmp_path / "pred-1--no-temporal" / "meta.json").read_text())
    assert meta["config"]["temporal"] is False
