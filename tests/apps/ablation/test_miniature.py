"""The miniature ablation end to end: artefacts agree, rows share samples, priors come from other logs."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch

import priormap_perception
from priormap.data.av2_reader import AV2Reader
from priormap.errors import FailedPrecondition, InvalidArgument
from priormap_apps.ablation.config import DEFAULT_ROWS, REMOVED, ROWS, WITHOUT_PRIOR, miniature, preset
from priormap_apps.ablation.run import claim_row, ensure_world, run_ablation
from priormap_apps.ablation.seeds_report import write_summary
from priormap_apps.cli.main import main
from priormap_apps.evaluation.predictions import read_predictions
from priormap_perception.train.checkpoint import read_checkpoint

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def ablation(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any], list[str]]:
    root = tmp_path_factory.mktemp("ablation")
    world, out = root / "world", root / "out"
    messages: list[str] = []
    results = run_ablation(miniature(), world, out, say=messages.append)
    return world, out, results, messages


def test_artefacts_exist(ablation: tuple[Path, Path, dict[str, Any], list[str]]) -> None:
    _, out, results, _ = ablation
    for name in ("results.json", "results.md", "bars.png", "pr_map.png", "training.png", "eval/metrics.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "results.json").read_text()) == results
    assert [r["name"] for r in results["rows"]] == list(DEFAULT_ROWS)
    table = (out / "results.md").read_text()
    for row in results["rows"]:
        assert f"| {row['label']} |" in table
    assert "| Setting | CDS | mAP | mATE | mASE | mAOE | AP_ped | AP_div | AP_bound | mAP |" in table
    removed = table.split("The prior removed at inference")[1].split("\n\n")[1]
    assert [line.split(" | ")[0] for line in removed.splitlines()[2:]] == [
        f"| {row['label']}" for row in results["rows"] if row["store"] is not None
    ]


def test_every_row_on_the_same_samples(ablation: tuple[Path, Path, dict[str, Any], list[str]]) -> None:
    world, out, results, _ = ablation
    samples = {(s["log_id"], s["timestamp_ns"]) for s in results["samples"]}
    val_logs = set(AV2Reader(world, "val").log_ids())
    assert samples and {log for log, _ in samples} == val_logs
    for row in results["rows"]:
        predictions = read_predictions(out / "rows" / row["name"] / "predictions")
        assert set(predictions.sample_ids()) == samples
        overall = next(r for r in row["results"] if r["subset"] == "all")
        assert overall["num_samples"] == len(samples)
    subsets = [r["subset"] for r in results["rows"][0]["results"]]
    assert subsets == ["all", "overlap 1", "overlap 2"]


def test_numbers_finite_and_in_range(ablation: tuple[Path, Path, dict[str, Any], list[str]]) -> None:
    _, _, results, _ = ablation
    for row in results["rows"]:
        overall = next(r for r in row["results"] if r["subset"] == "all")
        det, mapping = overall["detection"], overall["mapping"]
        for key in ("CDS", "mAP"):
            assert math.isfinite(det[key]) and 0.0 <= det[key] <= 1.0
        assert 0.0 <= det["mATE"] <= 2.0 and 0.0 <= det["mASE"] <= 1.0 and 0.0 <= det["mAOE"] <= math.pi
        assert 0.0 <= mapping["mAP"] <= 1.0
        for ap in mapping["AP"].values():
            assert 0.0 <= ap <= 1.0


def test_no_prior_row_has_no_map_bev(ablation: tuple[Path, Path, dict[str, Any], list[str]]) -> None:
    _, _, results, _ = ablation
    rows = {r["name"]: r for r in results["rows"]}
    assert rows["no-prior"]["map_bev_channels"] == 0
    assert rows["no-prior"]["mean_prior_points"] == 0
    assert rows["no-prior"]["prior"] == "none"
    for name in ("geometry", "semantic", "semantic-top2", "oracle"):
        assert rows[name]["map_bev_channels"] > 0
        assert rows[name]["mean_prior_points"] > 0


def test_prior_rows_report_how_much_of_the_map_their_prior_covers(
    ablation: tuple[Path, Path, dict[str, Any], list[str]],
) -> None:
    _, out, results, _ = ablation
    rows = {r["name"]: r for r in results["rows"]}
    assert rows["no-prior"]["map_coverage_by_log"] is None
    val_logs = set(results["subsets"]["all"])
    for name in ("geometry", "semantic", "semantic-top2", "oracle"):
        by_log = rows[name]["map_coverage_by_log"]
        assert set(by_log) == val_logs and all(0.0 <= v <= 1.0 for v in by_log.values())
    # the held-out drive revisits a train drive's streets: the true-depth prior covers most of its map
    assert min(rows["oracle"]["map_coverage_by_log"].values()) > 0.5
    assert "Prior coverage" in (out / "results.md").read_text()


def test_prior_rows_also_run_with_the_prior_removed(
    ablation: tuple[Path, Path, dict[str, Any], list[str]],
) -> None:
    _, out, results, _ = ablation
    for row in results["rows"]:
        without = row["results_without_prior"]
        if row["store"] is None:
            assert without is None
            continue
        assert [r["subset"] for r in without] == [r["subset"] for r in row["results"]]
        row_dir = out / "rows" / row["name"]
        directory = row_dir / ("predictions" + WITHOUT_PRIOR)
        removed, kept = read_predictions(directory), read_predictions(row_dir / "predictions")
        assert removed.meta.prior == REMOVED
        assert removed.sample_ids() == kept.sample_ids()
        provenance = json.loads((directory / "provenance.json").read_text())
        assert provenance["map_bev_channels"] == row["map_bev_channels"]
        assert all("prior_points" not in s for s in provenance["samples"])
        # The same checkpoint reads an empty patch: the boxes move (the prior reached the network before).
        # After two steps the prior branch weighs little, so any change counts (inference is deterministic).
        assert removed.detections is not None and kept.detections is not None
        assert len(removed.detections) == len(kept.detections)
        columns = ["tx_m", "ty_m", "score"]
        moved = removed.detections[columns].to_numpy() != kept.detections[columns].to_numpy()
        assert moved.any()


def test_priors_come_only_from_other_logs(ablation: tuple[Path, Path, dict[str, Any], list[str]]) -> None:
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    world, out, results, _ = ablation
    train_logs = set(AV2Reader(world, "train").log_ids())
    val_logs = set(AV2Reader(world, "val").log_ids())
    for store in ("geometry", "semantic", "oracle"):
        service = MapTileService(MapStore(str(out / "stores" / store), create=False))
        try:
            assert {m.meta.log_id for m in service.list_traversals()} == train_logs
        finally:
            service.close()
    for row in results["rows"]:
        if row["store"] is None:
            continue
        used_any = False
        for key, traversals in row["prior_sources"].items():
            log_id = key.split("@")[0]
            assert log_id in val_logs
            assert log_id not in traversals
            assert set(traversals) <= train_logs
            used_any |= bool(traversals)
        assert used_any, row["name"]


def test_top2_queries_keep_at_most_two_layers_per_tile(
    ablation: tuple[Path, Path, dict[str, Any], list[str]],
) -> None:
    from priormap_maptile.service import MapTileService
    from priormap_maptile.store import MapStore

    world, out, _, _ = ablation
    reader = AV2Reader(world, "train")
    service = MapTileService(MapStore(str(out / "stores" / "semantic"), create=False))
    try:
        log_id = reader.log_ids()[0]
        ts = reader.lidar_timestamps(log_id)[0]
        query = service.make_query(
            city="SYN",
            city_T_ego=reader.city_T_ego(log_id, ts),
            range_m=80.0,
            query_time_ns=ts,
            current_log_id=log_id,
            layer_policy="largest_k",
            k=2,
        )
        patch = service.get_patch(query)
        per_tile: dict[object, int] = {}
        for pl in patch.layers:
            per_tile[pl.layer.tile] = per_tile.get(pl.layer.tile, 0) + 1
            assert pl.layer.log_id != log_id
        assert per_tile and max(per_tile.values()) <= 2
    finally:
        service.close()


def test_resume_skips_finished_stages(ablation: tuple[Path, Path, dict[str, Any], list[str]]) -> None:
    world, out, results, _ = ablation
    messages: list[str] = []
    again = run_ablation(miniature(), world, out, say=messages.append)
    assert any("world: reusing" in m for m in messages)
    assert not any(m.startswith("store ") for m in messages)
    prior_rows = sum(r["store"] is not None for r in results["rows"])
    assert sum("skipping" in m for m in messages) == 2 * len(DEFAULT_ROWS) + prior_rows
    assert [r["results"] for r in again["rows"]] == [r["results"] for r in results["rows"]]


def test_cli_rejects_bad_rows_and_world(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], tmp_path: Path
) -> None:
    world, _, _, _ = ablation
    with pytest.raises(InvalidArgument):
        preset("miniature", rows=("dinov3",))
    with pytest.raises(SystemExit) as exc:
        main(["ablation", "--world", str(world), "--out", str(tmp_path), "--rows", "bogus"])
    assert exc.value.code == 2
    # the existing world does not match the standard preset: one line, exit code 2, nothing trained
    assert main(["ablation", "--world", str(world), "--out", str(tmp_path), "--preset", "standard"]) == 2
    # so does a world size other than the one it was generated with
    assert main(["ablation", "--world", str(world), "--out", str(tmp_path), "--num-logs", "4"]) == 2
    # and a split that leaves one train log
    assert main(["ablation", "--world", str(world), "--out", str(tmp_path), "--num-val-logs", "2"]) == 2
    # an unknown model preset, or one with a variant (each row adds its own)
    for model in ("huge", "tiny:geometry"):
        assert main(["ablation", "--world", str(world), "--out", str(tmp_path), "--model", model]) == 2
    assert not (tmp_path / "rows").exists()


def test_resume_with_other_settings_is_refused(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], monkeypatch: pytest.MonkeyPatch
) -> None:
    world, out, _, _ = ablation
    spec_path = out / "rows" / "no-prior" / "row.json"
    before = spec_path.read_bytes()
    checkpoint = (out / "rows" / "no-prior" / "train" / "last.pt").read_bytes()
    messages: list[str] = []
    with pytest.raises(FailedPrecondition, match="steps"):
        run_ablation(preset("miniature", steps=3), world, out, say=messages.append)
    # refused before any store or training work, and nothing of the finished rows changed
    assert not any(m.startswith(("store ", "train ")) for m in messages)
    assert spec_path.read_bytes() == before
    assert (out / "rows" / "no-prior" / "train" / "last.pt").read_bytes() == checkpoint
    # another model setting is another run too
    with pytest.raises(FailedPrecondition, match="model"):
        run_ablation(preset("miniature", model_settings=("perspective.weight=0",)), world, out)
    assert spec_path.read_bytes() == before
    with pytest.raises(InvalidArgument, match="bogus"):
        preset("miniature", model_settings=("bogus.field=1",))
    # another learning rate too; one outside (0, 1] is refused
    with pytest.raises(FailedPrecondition, match="lr"):
        run_ablation(preset("miniature", lr=5e-3), world, out)
    for lr in (0.0, -1e-3, 2.0):
        with pytest.raises(InvalidArgument, match="lr"):
            preset("miniature", lr=lr)
    # training streams of pieces of logs too (rows of whole-log streams record no segment)
    assert "segment" not in json.loads(before)
    with pytest.raises(FailedPrecondition, match="segment"):
        run_ablation(preset("miniature", segment=2), world, out)
    with pytest.raises(InvalidArgument, match="segment"):
        preset("miniature", segment=-1)
    assert spec_path.read_bytes() == before
    # and so is a row trained by a model version that trains differently from one seed
    assert json.loads(before)["model_version"] == priormap_perception.MODEL_VERSION
    with monkeypatch.context() as patch:
        patch.setattr(priormap_perception, "MODEL_VERSION", "priormap-perception/0")
        with pytest.raises(FailedPrecondition, match="model_version"):
            run_ablation(miniature(), world, out, say=messages.append)
    assert spec_path.read_bytes() == before


def test_model_settings_reach_every_row(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], tmp_path: Path
) -> None:
    world, out, _, _ = ablation
    config = preset("miniature", rows=("no-prior", "geometry"), model_settings=("perspective.weight=0",))
    results = run_ablation(config, world, tmp_path / "p0", stores=out / "stores")
    assert results["config"]["model_settings"] == ["perspective.weight=0"]
    for row in ("no-prior", "geometry"):
        spec = json.loads((tmp_path / "p0" / "rows" / row / "row.json").read_text())
        assert spec["model"]["perspective"]["weight"] == 0
        trained = read_checkpoint(tmp_path / "p0" / "rows" / row / "train" / "last.pt")
        assert trained["config"]["perspective"]["weight"] == 0
        assert not any(k.startswith("perspective.") for k in trained["model"])
    assert "with `perspective.weight=0`" in (tmp_path / "p0" / "results.md").read_text()


def test_a_call_with_some_rows_keeps_the_finished_others(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], tmp_path: Path
) -> None:
    world, out, results, _ = ablation
    # every default row is finished here: a call that names one reports them all and retrains nothing
    messages: list[str] = []
    again = run_ablation(preset("miniature", rows=("semantic",)), world, out, say=messages.append)
    assert [r["name"] for r in again["rows"]] == again["config"]["rows"] == list(DEFAULT_ROWS)
    assert [r["results"] for r in again["rows"]] == [r["results"] for r in results["rows"]]
    assert not any(m.startswith(("train ", "predict ")) and "skipping" not in m for m in messages)
    # rows of other settings, and unfinished ones, stay out of the table, and are left as they are
    mixed = tmp_path / "mixed"
    run_ablation(preset("miniature", rows=("no-prior",), steps=3), world, mixed, stores=out / "stores")
    shutil.copytree(out / "rows" / "semantic", mixed / "rows" / "semantic")
    claim_row(miniature(), ROWS["oracle"], mixed)
    other = (mixed / "rows" / "no-prior" / "train" / "last.pt").read_bytes()
    messages = []
    config = preset("miniature", rows=("geometry",))
    got = run_ablation(config, world, mixed, say=messages.append, stores=out / "stores")
    assert [r["name"] for r in got["rows"]] == ["geometry", "semantic"]
    assert "rows/no-prior: made with other settings, not in this table" in messages
    assert "rows/oracle: not finished, not in this table (`--rows oracle` finishes it)" in messages
    assert not (mixed / "rows" / "oracle" / "train").exists()
    assert (mixed / "rows" / "no-prior" / "train" / "last.pt").read_bytes() == other
    semantic = next(r for r in results["rows"] if r["name"] == "semantic")
    assert next(r for r in got["rows"] if r["name"] == "semantic")["results"][0] == semantic["results"][0]


def test_another_model_preset_trains_every_row_and_is_another_run(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], tmp_path: Path
) -> None:
    world, out, _, _ = ablation
    fine = tmp_path / "fine"
    argv = ["ablation", "--world", str(world), "--out", str(fine), "--stores", str(out / "stores")]
    assert main([*argv, "--model", "tiny-fine", "--rows", "no-prior", "geometry"]) == 0
    # rows train with deterministic kernels, and torch's process-wide setting is put back afterwards
    assert json.loads((fine / "rows" / "geometry" / "row.json").read_text())["deterministic"] is True
    assert not torch.are_deterministic_algorithms_enabled()
    results = json.loads((fine / "results.json").read_text())
    assert results["config"]["model"] == "tiny-fine"
    for row, variant in (("no-prior", "no-prior"), ("geometry", "geometry")):
        trained = read_checkpoint(fine / "rows" / row / "train" / "last.pt")
        assert trained["config"]["name"] == f"tiny-fine:{variant}" and trained["config"]["grid"]["size"] == 64
    assert "`tiny-fine`" in (fine / "results.md").read_text()
    # the default preset's rows in that directory would be another run: refused, nothing changed
    spec = (fine / "rows" / "no-prior" / "row.json").read_bytes()
    with pytest.raises(FailedPrecondition, match="model"):
        run_ablation(preset("miniature", rows=("no-prior",)), world, fine, stores=out / "stores")
    assert (fine / "rows" / "no-prior" / "row.json").read_bytes() == spec


def test_another_seed_reads_the_first_runs_stores(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], tmp_path: Path
) -> None:
    world, out, _, _ = ablation
    stores = out / "stores"
    before = sorted(str(p.relative_to(stores)) for p in stores.rglob("*"))
    messages: list[str] = []
    config = preset("miniature", seed=1, rows=("no-prior", "semantic"))
    results = run_ablation(config, world, tmp_path / "seed1", say=messages.append, stores=stores)
    assert not any(m.startswith("store ") for m in messages)  # nothing rebuilt
    assert not (tmp_path / "seed1" / "stores").exists()
    assert sorted(str(p.relative_to(stores)) for p in stores.rglob("*")) == before
    assert results["config"]["seed"] == 1
    rows = {r["name"]: r for r in results["rows"]}
    assert rows["semantic"]["mean_prior_points"] > 0
    assert json.loads((tmp_path / "seed1" / "rows" / "semantic" / "row.json").read_text())["seed"] == 1

    # The two runs side by side: the rows both have, each seed's scores and the paired differences.
    assert main(["ablation-seeds", str(tmp_path / "seed1"), str(out), "--out", str(tmp_path / "seeds")]) == 0
    summary = json.loads((tmp_path / "seeds" / "seeds.json").read_text())
    assert summary["seeds"] == [0, 1] and list(summary["rows"]) == ["no-prior", "semantic"]
    first = {r["name"]: r for r in json.loads((out / "results.json").read_text())["rows"]}

    def mapping_map(row: dict[str, Any], key: str = "results") -> float:
        value: float = next(r for r in row[key] if r["subset"] == "all")["mapping"]["mAP"]
        return value

    semantic = summary["rows"]["semantic"]
    assert semantic["map_map"] == [mapping_map(first["semantic"]), mapping_map(rows["semantic"])]
    assert semantic["map_without"][1] == mapping_map(rows["semantic"], "results_without_prior")
    assert summary["rows"]["no-prior"]["map_without"] == [None, None]  # nothing to remove
    text = (tmp_path / "seeds" / "seeds.md").read_text()
    paired = mapping_map(rows["semantic"]) - mapping_map(rows["no-prior"])
    assert f"{mapping_map(first['semantic']) - mapping_map(first['no-prior']):+.3f} / {paired:+.3f}" in text
    assert (tmp_path / "seeds" / "seeds.png").stat().st_size > 0
    # Paired exactly: each seed's prior row starts with its camera-only twin's losses (same weights as a
    # function, same batches, same image masks), up to rounding: the two fusers sum over other channel
    # counts. The yawness target of the quality loss is a threshold (cos > 0) that a rounding can flip,
    # so that part and the total that holds it are left out; the matching can swap two near-tied queries
    # of one class (the class loss unchanged, the box loss off by ~1e-4), so the box part gets 1e-3. The
    # old pairing differed in every part by far more.
    for run in (out, tmp_path / "seed1"):
        first_rows = []
        for name in ("no-prior", "semantic"):
            with (run / "rows" / name / "train" / "metrics.csv").open(newline="") as f:
                first_rows.append(next(csv.DictReader(f)))
        twin_row, prior_row = first_rows
        assert twin_row["step"] == prior_row["step"] == "1"
        for part in set(twin_row) - {"step", "lr", "grad_norm", "loss", "det_quality"}:
            tolerance = 1e-3 if part == "det_box" else 1e-5
            assert float(prior_row[part]) == pytest.approx(float(twin_row[part]), rel=tolerance), part
    for twin in semantic["twins"]:
        assert twin["steps"][0] == 1 and twin["relative"][0] < 1e-3
    assert "twins" not in summary["rows"]["no-prior"]
    assert "Paired rows in training" in (tmp_path / "seeds" / "seeds.md").read_text()
    assert (tmp_path / "seeds" / "twins.png").stat().st_size > 0
    ap = next(r for r in rows["semantic"]["results"] if r["subset"] == "all")["mapping"]["AP"]
    assert semantic["map_ap"][1] == ap and summary["rows"]["no-prior"]["map_ap_without"] == [None, None]
    # each seed's paired difference again, re-scored from the rows' predictions, with its sampling interval
    boot_out = tmp_path / "seeds-boot"
    argv = ["ablation-seeds", str(tmp_path / "seed1"), str(out), "--out", str(boot_out)]
    assert main([*argv, "--bootstrap", "40"]) == 2  # no --world: nothing to re-score against
    assert not boot_out.exists()
    assert main([*argv, "--bootstrap", "40", "--block", "2", "--world", str(world)]) == 0
    boot = json.loads((boot_out / "seeds.json").read_text())["rows"]
    assert "bootstrap" not in boot["no-prior"]
    for seed_index, row in enumerate((first, rows)):
        entry = boot["semantic"]["bootstrap"][seed_index]
        difference = mapping_map(row["semantic"]) - mapping_map(row["no-prior"])
        assert entry["delta"]["value"] == pytest.approx(difference, abs=1e-12)
        assert entry["delta"]["low"] <= entry["delta"]["high"] and entry["resamples"] == 40
    # the prior's own effect per seed (with against without it), and both means over the seeds
    for seed_index, row in enumerate((first, rows)):
        entry = boot["semantic"]["own_bootstrap"][seed_index]
        own = mapping_map(row["semantic"]) - mapping_map(row["semantic"], "results_without_prior")
        assert entry["delta"]["value"] == pytest.approx(own, abs=1e-12)
    for key in ("bootstrap", "own_bootstrap"):
        pooled = boot["semantic"][f"{key}_mean"]
        values = [entry["delta"]["value"] for entry in boot["semantic"][key]]
        assert pooled["num_trainings"] == 2 and pooled["mean"] == pytest.approx(sum(values) / 2, abs=1e-12)
        assert pooled["total"]["low"] <= pooled["total"]["high"]
    assert "own_bootstrap" not in boot["no-prior"]
    text = (boot_out / "seeds.md").read_text()
    assert "Sampling intervals" in text and "The prior's own effect" in text
    assert (boot_out / "paired.png").stat().st_size > 0 and (boot_out / "own.png").stat().st_size > 0
    # one seed twice, or runs that differ in more than the seed, are refused
    assert main(["ablation-seeds", str(out), str(out), "--out", str(tmp_path / "bad")]) == 2
    other = tmp_path / "other"
    other.mkdir()
    changed = json.loads((out / "results.json").read_text())
    changed["config"].update(seed=5, steps=3)
    (other / "results.json").write_text(json.dumps(changed))
    with pytest.raises(FailedPrecondition, match="steps"):
        write_summary([out, other], tmp_path / "bad")
    changed = json.loads((out / "results.json").read_text())
    assert changed["model_version"] == priormap_perception.MODEL_VERSION
    changed["config"]["seed"], changed["model_version"] = 5, "priormap-perception/1"
    (other / "results.json").write_text(json.dumps(changed))
    with pytest.raises(FailedPrecondition, match="model_version"):
        write_summary([out, other], tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_stores_of_other_build_settings_are_not_completed(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import dataclasses

    from priormap_apps.ablation import stores as stores_module
    from priormap_apps.ablation.stores import build_stores

    world, out, _, _ = ablation
    stores = out / "stores"
    before = sorted(str(p.relative_to(stores)) for p in stores.rglob("*"))
    recorded = json.loads((stores / "stores.json").read_text())
    assert recorded["planes"] == miniature().planes and recorded["builder_version"].startswith("priormap-")
    with pytest.raises(FailedPrecondition, match="planes"):
        build_stores(dataclasses.replace(miniature(), planes=8), world, stores, say=lambda _: None)
    # nor stores of another world: a store holds the train logs of the world it was built from
    with pytest.raises(FailedPrecondition, match="num_logs"):
        build_stores(dataclasses.replace(miniature(), num_logs=4), world, stores, say=lambda _: None)
    with monkeypatch.context() as patch:
        patch.setattr(stores_module, "BUILDER_VERSION", "priormap-mapbuilder/0")
        with pytest.raises(FailedPrecondition, match="builder_version"):
            build_stores(miniature(), world, stores, say=lambda _: None)
    assert sorted(str(p.relative_to(stores)) for p in stores.rglob("*")) == before
    # stores without a record of their settings are not completed either
    (tmp_path / "unknown" / "geometry").mkdir(parents=True)
    with pytest.raises(FailedPrecondition, match=r"stores\.json"):
        build_stores(miniature(), world, tmp_path / "unknown", say=lambda _: None)


def test_eval_prior_compares_stores_as_the_model_receives_them(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    world, out, _, _ = ablation
    stores = out / "stores"
    # The miniature's vision stores use the oracle reconstruction: the same points as the oracle store.
    argv = ["eval-prior", "--store", str(stores / "geometry"), "--reference", str(stores / "oracle")]
    argv += ["--data", str(world), "--interval", "2", "--threshold", "0.05", "0.5", "--out", str(tmp_path)]
    assert main(argv) == 0
    assert "| " + str(stores / "geometry") + " |" in capsys.readouterr().out
    payload = json.loads((tmp_path / "prior_accuracy.json").read_text())
    result = payload["stores"][str(stores / "geometry")]
    assert result["samples"] == len(payload["samples"]) > 0 and result["points"] > 0
    assert result["accuracy"] == [1.0, 1.0] and result["completeness"] == [1.0, 1.0]
    assert (tmp_path / "prior_accuracy.png").is_file()
    assert result["store"] == str(stores / "geometry")
    with pytest.raises(SystemExit):
        main(["eval-prior", "--store", str(stores / "geometry"), "--data", str(world)])  # no --reference
    capsys.readouterr()
    assert main([*argv, "--labels", "a", "b"]) == 2
    assert "labels" in capsys.readouterr().err


def test_sweep_settings_reach_the_store_record() -> None:
    config = preset("standard", planes=96, sweep_offsets=(-2, -1, 1, 2), sweep_cross_camera=True)
    settings = config.store_settings()
    assert settings["planes"] == 96 and settings["sweep_offsets"] == [-2, -1, 1, 2]
    assert settings["sweep_cross_camera"] is True
    assert preset("standard").store_settings()["planes"] == 32
    larger = preset("standard", num_logs=16, val_logs=4)
    assert (larger.num_logs, larger.val_logs) == (16, 4)
    assert larger.store_settings()["num_logs"] == 16 and larger.store_settings()["val_logs"] == 4
    with pytest.raises(InvalidArgument, match="val_logs"):
        preset("standard", num_logs=4, val_logs=4)


def test_small_trains_on_pieces_of_logs_unless_told_otherwise() -> None:
    assert preset("small").segment == 4
    assert preset("small", segment=0).segment == 0
    assert preset("standard").segment == 0 and preset("miniature").segment == 0


def test_a_world_with_only_some_of_its_logs_is_refused(tmp_path: Path) -> None:
    """The demo writes 4 logs of the 16-log `small` world: same settings, not an ablation's world."""
    config = preset("small")
    recorded = {
        "seed": config.world_seed,
        "num_logs": config.num_logs,
        "num_frames": config.num_frames,
        "width_px": config.width_px,
        "val_logs": config.val_logs,
    }
    (tmp_path / "world.json").write_text(json.dumps({"config": recorded, "written_logs": [0, 2, 5, 13]}))
    with pytest.raises(FailedPrecondition, match="holds 4 of its 16 logs"):
        ensure_world(config, tmp_path, say=lambda _: None)
    (tmp_path / "world.json").write_text(json.dumps({"config": recorded, "written_logs": list(range(16))}))
    messages: list[str] = []
    ensure_world(config, tmp_path, say=messages.append)
    assert messages == [f"world: reusing {tmp_path}"]


def test_stores_only_builds_the_rows_stores_and_trains_nothing(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    world, _, _, _ = ablation
    out = tmp_path / "stores-first"
    args = ["ablation", "--world", str(world), "--out", str(out), "--rows", "no-prior", "geometry"]
    assert main([*args, "--stores-only"]) == 0
    printed = capsys.readouterr().out
    train_logs = len(AV2Reader(world, "train").log_ids())
    assert f"stores ready in {out / 'stores'}: geometry {train_logs} traversals" in printed
    assert (out / "stores" / "geometry").is_dir() and not (out / "stores" / "semantic").exists()
    assert not (out / "rows").exists() and not (out / "results.json").exists()


def test_a_row_recorded_before_the_class_target_existed_is_the_same_row(tmp_path: Path) -> None:
    from priormap_apps.ablation.run import row_spec

    config, row = miniature(), ROWS["no-prior"]
    spec = row_spec(config, row)
    assert "cls_target" not in spec["model"]["detection"]  # SparseDrive's target: the record of before
    (tmp_path / "rows" / "no-prior").mkdir(parents=True)
    (tmp_path / "rows" / "no-prior" / "row.json").write_text(json.dumps(spec))
    claim_row(config, row, tmp_path)  # accepted as it is
    other = preset("miniature", model_settings=("detection.cls_target=centerness",))
    assert row_spec(other, row)["model"]["detection"]["cls_target"] == "centerness"
    with pytest.raises(FailedPrecondition, match="model"):
        claim_row(other, row, tmp_path)


def test_two_ranks_train_a_row_under_torch_distributed(
    ablation: tuple[Path, Path, dict[str, Any], list[str]], tmp_path: Path
) -> None:
    import dataclasses

    world, out, _, _ = ablation
    config = dataclasses.replace(miniature(), rows=("no-prior",), batch_size=2, ranks=2)
    messages: list[str] = []
    results = run_ablation(config, world, tmp_path / "r2", say=messages.append, stores=out / "stores")
    row = tmp_path / "r2" / "rows" / "no-prior"
    assert any("2 ranks" in m for m in messages)
    assert json.loads((row / "row.json").read_text())["ranks"] == 2
    assert read_checkpoint(row / "train" / "last.pt")["state"]["step"] == config.steps
    assert (row / "train.log").is_file()
    assert [r["name"] for r in results["rows"]] == ["no-prior"]
    with pytest.raises(InvalidArgument, match="ranks"):
        dataclasses.replace(config, ranks=3)  # 2 samples a step do not split over 3 ranks
