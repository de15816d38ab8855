"""`priormap eval` end to end: baseline side by side, coverage subsets, files, errors, sample selections.

Most tests run on the real fixture; the benchmark's sample selection needs camera images, which the
fixture lacks, so it is tested on a tiny synthetic world.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.feather as pa_feather
import pytest

from priormap.data.av2_reader import AV2Reader
from priormap.data.mapgt import MapGTConfig, map_polylines
from priormap.data.splits import protocol_index
from priormap.mapformat import TileKey
from priormap_apps.cli.main import main
from priormap_apps.evaluation.coverage import trajectory_tiles
from priormap_apps.evaluation.predictions import PredictionWriter
from priormap_apps.evaluation.predictions_columns import SampleId
from priormap_apps.world.generate import WorldConfig, generate_world
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore
from tests.core.data.av2_fixture import FIXTURE_ROOT, FIXTURE_SPLIT, LOG_ID

from .helpers import FIXTURE_SAMPLES, fixture_reader, ingest, write_oracle_predictions


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("eval")
    prior = write_oracle_predictions(root / "P", FIXTURE_SAMPLES, prior="vision")
    baseline = write_oracle_predictions(
        root / "B", FIXTURE_SAMPLES, prior="none", box_shift_m=(1.0, 0.0, 0.0), map_shift_m=0.75
    )
    # The fixture log's tiles are covered by one other log everywhere, by a second only in part:
    # it belongs to "overlap 1" and not to "overlap 2".
    reader = fixture_reader()
    xy = np.stack([reader.city_T_ego(*s).translation for s in FIXTURE_SAMPLES])
    own = sorted(trajectory_tiles(reader.city_name(LOG_ID), xy))
    # its layers reach beyond the tiles it drives through (points up to 60 m away)
    tiles = [*own, TileKey(own[0].city, own[0].tx + 1, own[0].ty)]
    service = MapTileService(MapStore(str(root / "map.zarr"), descriptor_dim=8), cache_bytes=1 << 20)
    ingest(service, "self", LOG_ID, tiles)
    ingest(service, "other-1", "other-log-1", tiles)
    ingest(service, "other-2", "other-log-2", own)
    service.close()
    return prior, baseline, root / "map.zarr"


def test_eval_with_baseline_and_coverage_subsets(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prior, baseline, store = runs
    out = tmp_path / "report"
    argv = ["eval", "--predictions", str(prior), "--baseline", str(baseline), "--data", str(FIXTURE_ROOT)]
    argv += ["--split", FIXTURE_SPLIT, "--store", str(store), "--out", str(out), "--bev", "1"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| Δ |" in printed and "overlap 1: predictions" in printed

    report = json.loads((out / "metrics.json").read_text())
    assert report["num_samples"] == len(FIXTURE_SAMPLES)
    assert report["subsets"] == {"all": [LOG_ID], "overlap 1": [LOG_ID], "overlap 2": []}
    results = {(r["run"], r["subset"]): r for r in report["results"]}
    ours, base = results[("predictions", "all")], results[("baseline", "all")]
    assert ours["detection"]["CDS"] == 1.0 and ours["mapping"]["mAP"] == pytest.approx(1.0)
    # the baseline's boxes are 1 m off: ATE 1 for isolated boxes, AP at 0.5/1 m lost
    assert 0.8 < base["detection"]["mATE"] <= 1.0 + 1e-9 and base["detection"]["CDS"] < 0.75
    # its map elements are 0.75 m off: AP at 0.5 m drops, 1.0/1.5 m stay perfect
    for name in ("ped_crossing", "divider", "boundary"):
        at_05, at_10, at_15 = base["mapping"]["AP_per_threshold"][name]
        assert at_05 < 1.0 and at_10 == pytest.approx(1.0) and at_15 == pytest.approx(1.0)
    # pooled over classes: the oracle hits everything at every threshold; the boxes shifted by 1 m hit
    # only where one lands near a neighbour of its class below 2 m
    assert ours["detection"]["pooled"]["recall"] == [1.0] * 4 == ours["detection"]["pooled"]["precision"]
    assert ours["detection"]["pooled"]["separation"] == [None] * 4  # no false positive to rank against
    shifted = base["detection"]["pooled"]
    assert shifted["recall"][1] < 0.1 < 0.9 < shifted["recall"][2] <= shifted["recall"][3]
    assert results[("predictions", "overlap 1")]["detection"] == ours["detection"]  # the same samples
    assert results[("predictions", "overlap 2")]["num_samples"] == 0
    assert results[("predictions", "overlap 2")]["detection"] is None
    assert (
        report["runs"]["predictions"]["prior"] == "vision" and report["runs"]["baseline"]["prior"] == "none"
    )

    markdown = (out / "metrics.md").read_text()
    assert "| Setting | CDS | mAP | mATE | mASE | mAOE | AP_ped | AP_div | AP_bound | mAP |" in markdown
    assert "### Coverage subsets" in markdown
    per_class = markdown.split("### Detection per class")[1].split("###")[0].strip().splitlines()
    header = "| Class | baseline AP | baseline CDS | baseline ATE | baseline AOE | predictions AP | "
    assert per_class[0] == header + "predictions CDS | predictions ATE | predictions AOE | #GT |"
    oracle_rows = [line.split(" | ")[5:9] for line in per_class[2:]]
    assert oracle_rows and all(cells == ["1.000", "1.000", "0.000", "0.000"] for cells in oracle_rows)
    assert "### Detection, all classes pooled" in markdown and "| baseline | 4 m |" in markdown
    names = sorted(p.name for p in out.glob("*.png"))
    assert "pr_predictions_all.png" in names and "pr_baseline_overlap_1.png" in names
    assert sum(n.startswith("bev_") for n in names) == 2
    assert all((out / n).stat().st_size > 10_000 for n in names)


def test_bad_predictions_exit_2_with_one_line(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prior, _, _ = runs
    broken = tmp_path / "broken"
    broken.mkdir()
    for f in prior.iterdir():
        if f.is_file():
            (broken / f.name).write_bytes(f.read_bytes())
    table = pa_feather.read_table(broken / "detections.feather").drop_columns(["score"])
    pa_feather.write_feather(table, broken / "detections.feather")
    argv = ["eval", "--predictions", str(broken), "--data", str(FIXTURE_ROOT), "--split", FIXTURE_SPLIT]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "detections.feather:score" in err[0] and "missing column" in err[0]


def test_unknown_sample_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    directory = write_oracle_predictions(tmp_path / "P", FIXTURE_SAMPLES[:1])
    meta = json.loads((directory / "meta.json").read_text())
    meta["samples"].append({"log_id": LOG_ID, "timestamp_ns": 12345})
    (directory / "meta.json").write_text(json.dumps(meta))
    argv = ["eval", "--predictions", str(directory), "--data", str(FIXTURE_ROOT), "--split", FIXTURE_SPLIT]
    assert main([*argv, "--no-roi"]) == 2
    assert "12345" in capsys.readouterr().err


def test_protocol_mode_on_a_split_without_images_exits_2(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The fixture has no camera images: no sweep is synchronised, so the benchmark has no sample there.
    prior, _, _ = runs
    out = tmp_path / "report"
    argv = ["eval", "--predictions", str(prior), "--data", str(FIXTURE_ROOT), "--split", FIXTURE_SPLIT]
    assert main([*argv, "--samples", "protocol", "--no-roi", "--bev", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no protocol sample" in err[0]
    assert not out.exists()


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny synthetic world (one val log of 6 sweeps) whose first val sweep lacks one camera image."""
    root = tmp_path_factory.mktemp("world") / "w"
    generate_world(WorldConfig(seed=7, num_logs=2, num_frames=6, width_px=64, val_logs=1), root)
    reader = AV2Reader(root, "val")
    (log_id,) = reader.log_ids()
    reader.image_path(log_id, "ring_front_center", reader.lidar_timestamps(log_id)[0]).unlink()
    return root


def write_world_predictions(
    directory: Path, reader: AV2Reader, samples: list[SampleId], exact: set[SampleId]
) -> Path:
    """Predictions from the world's ground truth: exact at the `exact` samples, 2 m off at the others."""
    with PredictionWriter(directory, model="oracle", prior="none", split=reader.split) as writer:
        for log_id, ts in samples:
            shift = 0.0 if (log_id, ts) in exact else 2.0
            b = reader.boxes(log_id, ts)
            assert b is not None
            keep = b.num_interior_pts > 0
            writer.add_detections(
                log_id,
                ts,
                b.center_m[keep] + np.array([shift, 0.0, 0.0]),
                b.size_lwh_m[keep],
                b.yaw_rad[keep],
                [c for c, k in zip(b.category, keep, strict=True) if k],
                np.linspace(1.0, 0.5, int(keep.sum())),
            )
            elements = map_polylines(reader.vector_map(log_id), reader.city_T_ego(log_id, ts), MapGTConfig())
            writer.add_map(
                log_id, ts, elements.points_m + np.float32(shift), elements.labels, np.ones(len(elements))
            )
    return directory


def test_protocol_mode_evaluates_exactly_the_benchmark_samples(world: Path, tmp_path: Path) -> None:
    reader = AV2Reader(world, "val")
    (log_id,) = reader.log_ids()
    sweeps = reader.lidar_timestamps(log_id)
    protocol = [(key.log_id, key.timestamp_ns) for key in protocol_index(reader)]
    # Sweep 0 is not synchronised: the protocol keeps sweeps 1 to 5 and takes every 5th, sweep 1 alone
    # (every 5th sweep of the log would be sweeps 0 and 5).
    assert len(sweeps) == 6 and protocol == [(log_id, sweeps[1])]
    # Every sweep has predictions, exact only at the protocol sample: another sample counted costs score.
    predictions = write_world_predictions(
        tmp_path / "P", reader, [(log_id, ts) for ts in sweeps], exact=set(protocol)
    )
    argv = ["eval", "--predictions", str(predictions), "--data", str(world), "--split", "val"]
    argv += ["--no-roi", "--bev", "0"]

    assert main([*argv, "--samples", "protocol", "--out", str(tmp_path / "protocol")]) == 0
    report = json.loads((tmp_path / "protocol" / "metrics.json").read_text())
    assert report["num_samples"] == len(protocol)
    (result,) = report["results"]
    assert result["num_samples"] == len(protocol)
    assert result["detection"]["CDS"] == 1.0 and result["mapping"]["mAP"] == pytest.approx(1.0)

    # The default evaluates every listed sweep, the five shifted ones too.
    assert main([*argv, "--out", str(tmp_path / "listed")]) == 0
    report = json.loads((tmp_path / "listed" / "metrics.json").read_text())
    (result,) = report["results"]
    assert report["num_samples"] == len(sweeps) and result["num_samples"] == len(sweeps)
    assert result["detection"]["CDS"] < 0.9 and result["mapping"]["mAP"] < 0.5


def test_bootstrap_of_the_map_difference(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prior, baseline, _ = runs
    out = tmp_path / "report"
    argv = ["eval", "--predictions", str(prior), "--baseline", str(baseline), "--data", str(FIXTURE_ROOT)]
    argv += ["--split", FIXTURE_SPLIT, "--out", str(out), "--bev", "0", "--no-roi"]
    assert main([*argv, "--bootstrap", "100", "--block", "2"]) == 0
    printed = capsys.readouterr().out
    assert "map mAP, predictions - baseline: +" in printed and "3 blocks of up to 2 samples" in printed
    result = json.loads((out / "bootstrap.json").read_text())
    metrics = {r["run"]: r for r in json.loads((out / "metrics.json").read_text())["results"]}
    difference = metrics["predictions"]["mapping"]["mAP"] - metrics["baseline"]["mapping"]["mAP"]
    assert result["delta"]["value"] == pytest.approx(difference) and difference > 0.1
    assert result["num_samples"] == len(FIXTURE_SAMPLES) and result["resamples"] == 100
    # the baseline's elements are 0.75 m off in every sample: it loses in every resample
    assert result["share_above_zero"] == 1.0 and 0 < result["delta"]["low"] <= result["delta"]["high"]


def test_bootstrap_without_a_baseline_exits_2_and_writes_nothing(
    runs: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prior, baseline, _ = runs
    out = tmp_path / "report"
    argv = ["eval", "--predictions", str(prior), "--data", str(FIXTURE_ROOT), "--split", FIXTURE_SPLIT]
    assert main([*argv, "--out", str(out), "--bootstrap", "10"]) == 2
    assert "needs --baseline" in capsys.readouterr().err
    assert (
        main([*argv, "--baseline", str(baseline), "--out", str(out), "--bootstrap", "10", "--block", "0"])
        == 2
    )
    assert "block" in capsys.readouterr().err
    assert not out.exists()
