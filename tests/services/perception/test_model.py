"""Shapes of every stage, gradients to every parameter, prior / no-prior / empty-prior, checkpoints."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from priormap.errors import InvalidArgument
from priormap_apps.cli.main import main
from priormap_perception.model.config_io import (
    config_from_dict,
    config_to_dict,
    load_config,
    with_overrides,
    write_config,
)
from priormap_perception.model.decode import decode_detections, decode_map
from priormap_perception.model.denoising import make_denoising
from priormap_perception.model.fpn import unit_scale
from priormap_perception.model.losses import Targets, total_loss
from priormap_perception.model.model import ModelInputs, PerceptionModel
from priormap_perception.model.presets import preset
from priormap_perception.train.checkpoint import load_model, read_checkpoint, save_checkpoint

from .fixtures import make_batch


@pytest.fixture(scope="module")
def model() -> PerceptionModel:
    torch.manual_seed(0)
    return PerceptionModel(preset("tiny"))


def test_presets_and_config_round_trip() -> None:
    paper = preset("paper")
    assert paper.num_cameras == 7 and paper.image_hw == (480, 704) and paper.backbone.arch == "vovnet"
    assert paper.lss.num_bins == 118 and paper.grid.size == 128 and paper.detection.num_anchors == 900
    assert paper.map_encoder is not None and paper.map_encoder.voxel_m == (0.2, 0.2, 0.2)
    assert preset("paper-16").lss.stride == 16
    assert preset("tiny:no-prior").map_encoder is None
    geometry = preset("tiny:geometry").map_encoder
    assert geometry is not None and not geometry.use_descriptor and geometry.point_channels == 4
    for name in ("paper", "tiny:no-prior", "tiny:geometry"):
        assert config_from_dict(config_to_dict(preset(name))) == preset(name)
    with pytest.raises(InvalidArgument):
        preset("huge")
    with pytest.raises(InvalidArgument):
        preset("tiny:lidar")
    with pytest.raises(InvalidArgument):  # map voxels that do not land on the BEV grid
        dataclasses.replace(preset("tiny"), grid=dataclasses.replace(preset("tiny").grid, size=64))


def test_settings_override_one_field_each_and_are_checked() -> None:
    base = preset("tiny:no-prior")
    cfg = with_overrides(
        base, ["fpn.unit_scale=true", "detection.decoder.num_layers=3", "lss.depth_range_m=[1, 50, 2.5]"]
    )
    assert cfg.fpn.unit_scale and cfg.detection.decoder.num_layers == 3
    assert cfg.lss.depth_range_m == (1.0, 50.0, 2.5) and isinstance(cfg.lss.depth_range_m[0], float)
    assert cfg.mapping == base.mapping and cfg.grid == base.grid  # nothing else moved
    assert cfg.name == "tiny:no-prior+fpn.unit_scale=true+detection.decoder.num_layers=3" + (
        "+lss.depth_range_m=[1, 50, 2.5]"
    )
    assert config_from_dict(config_to_dict(cfg)) == cfg
    assert with_overrides(base, []) is base
    bad = [
        "fpn.unit_scale=1",  # a bool field takes true / false only
        "detection.num_anchors=1.5",
        "lss.depth_range_m=[1, 2]",  # wrong length
        "backbone.arch=vit",  # not one of the Literal's values
        "fpn.nope=1",
        "map_encoder.channels=8",  # the section is off in no-prior
        "fpn=3",
        "name=x",
        "unit_scale",
        "detection.decoder.embed_dims=64",  # the widths must agree
    ]
    for item in bad:
        with pytest.raises(InvalidArgument):
            with_overrides(base, [item])


def test_stage_shapes(model: PerceptionModel) -> None:
    cfg = model.config
    batch = make_batch(cfg)
    inputs = ModelInputs.from_batch(batch)
    model.eval()
    with torch.no_grad():
        pv = model.encode_images(inputs.images)
        out = model(inputs)
    h, w = cfg.image_hw
    assert [tuple(f.shape) for f in pv] == [(2, 7, 32, h // s, w // s) for s in (4, 8, 16, 32)]
    s = cfg.grid.size
    assert out.camera_bev.shape == (2, cfg.lss.channels, s, s)
    assert out.map_bev is not None and out.map_bev.shape == (2, 16, s, s)
    assert out.fused_bev.shape == (2, 32, s, s)
    assert out.depth_probs.shape == (2, 7, cfg.lss.num_bins, h // 8, w // 8)
    torch.testing.assert_close(out.depth_probs.sum(2), torch.ones(2, 7, h // 8, w // 8))
    det, mp = cfg.detection, cfg.mapping
    assert len(out.detection.layers) == det.decoder.num_layers
    assert out.detection.final.cls_logits.shape == (2, det.num_anchors, 26)
    assert out.detection.final.boxes.shape == (2, det.num_anchors, 11)
    assert out.detection.final.quality.shape == (2, det.num_anchors, 2)
    assert out.mapping.final.points_m.shape == (2, mp.num_anchors, 20, 2)
    assert out.mapping.final.cls_logits.shape == (2, mp.num_anchors, 3)
    assert out.memory.features.shape == (2, det.num_temporal, 32)
    dets = decode_detections(out.detection, det.num_output)
    assert len(dets) == 2 and dets[0].center_m.shape == (det.num_output, 3)
    assert bool((dets[0].score[:-1] >= dets[0].score[1:]).all()) and bool((dets[0].size_lwh_m > 0).all())
    lines = decode_map(out.mapping, mp.num_output)
    assert lines[1].points_m.shape == (mp.num_output, 20, 2) and int(lines[1].label.max()) < 3


def _open_map_weights(model: PerceptionModel) -> None:
    """Give the fuser's map weights small values: at zero they zero the map encoder's gradients at step 0."""
    fuse = model.fuser.fuse[0]
    assert isinstance(fuse, torch.nn.Conv2d)
    with torch.no_grad():
        torch.nn.init.normal_(fuse.weight[:, model.config.lss.channels :], std=0.01)


def test_tiny_fine_runs_the_same_model_on_a_finer_grid() -> None:
    """`tiny-fine` halves the BEV cell and keeps the prior voxel; every stage runs at 64 x 64 and trains."""
    tiny, fine = preset("tiny"), preset("tiny-fine")
    assert fine.grid.size == 2 * tiny.grid.size and fine.grid.cell_m == (1.6, 1.6)
    assert fine.map_encoder is not None and tiny.map_encoder is not None
    assert fine.map_encoder.voxel_m == tiny.map_encoder.voxel_m
    assert dataclasses.replace(fine, name="tiny", grid=tiny.grid, map_encoder=tiny.map_encoder) == tiny
    assert preset("tiny-fine:no-prior").map_encoder is None
    torch.manual_seed(0)
    model = PerceptionModel(fine).train()
    _open_map_weights(model)
    batch = make_batch(fine, prior_points=2000)
    out = model(ModelInputs.from_batch(batch))
    assert out.camera_bev.shape[-2:] == out.fused_bev.shape[-2:] == (64, 64)
    assert out.map_bev is not None and out.map_bev.shape[-2:] == (64, 64) and bool(out.map_bev.any())
    total_loss(out, Targets.from_batch(batch, fine), fine).total.backward()
    encoder_grads = [p.grad for n, p in model.named_parameters() if n.startswith("map_encoder.")]
    assert encoder_grads and all(g is not None and bool(g.abs().sum() > 0) for g in encoder_grads)


def test_unit_scale_normalises_each_frame_on_its_own() -> None:
    """Every frame's pyramid comes out at unit RMS, whatever its batch-mates, with levels in proportion."""
    raw = [torch.randn(2, 3, 4, 8 // 2**i, 12 // 2**i) * (1 + i) for i in range(4)]
    raw[0][1] *= 50.0  # frame 1 much louder than frame 0
    out = unit_scale(raw)
    for b in range(2):
        mean_square = torch.stack([f[b].pow(2).mean() for f in out]).mean()
        torch.testing.assert_close(mean_square, torch.tensor(1.0))
        ratios = [float(o[b].std() / r[b].std()) for o, r in zip(out, raw, strict=True)]
        assert max(ratios) == pytest.approx(min(ratios))  # one scalar per frame for all levels
    alone = unit_scale([f[:1] for f in raw])
    for a, o in zip(alone, out, strict=True):
        torch.testing.assert_close(a[0], o[0])  # frame 0 does not see frame 1
    # The model applies it: a trained-drift-sized pyramid reaches the heads at unit scale.
    torch.manual_seed(0)
    cfg = with_overrides(preset("tiny"), ["fpn.unit_scale=true"])
    inputs = ModelInputs.from_batch(make_batch(cfg))
    drifted = PerceptionModel(cfg).eval()
    with torch.no_grad():
        for conv in drifted.fpn.output:
            conv.weight.mul_(40.0)
            conv.bias.mul_(40.0)
        pv = drifted.encode_images(inputs.images)
    mean_square = torch.stack([f.pow(2).flatten(1).mean(1) for f in pv]).mean(0)  # (B,)
    torch.testing.assert_close(mean_square, torch.ones(2))
    off = PerceptionModel(dataclasses.replace(cfg, fpn=dataclasses.replace(cfg.fpn, unit_scale=False)))
    off.load_state_dict(drifted.state_dict())
    off.eval()
    with torch.no_grad():
        pv_off = off.encode_images(inputs.images)
    assert not torch.allclose(torch.stack([f.pow(2).mean() for f in pv_off]).mean(), torch.tensor(1.0))


def test_gradients_reach_every_parameter() -> None:
    """Two sequential frames (so temporal attention runs); every trainable parameter gets a gradient."""
    torch.manual_seed(0)
    model = PerceptionModel(preset("tiny"))
    # Deformable weights and polyline offsets start at zero (as SparseDrive), which zeroes the gradient of the
    # camera embedding behind them at step 0; give them small values so "non-zero gradient" is testable.
    for module in model.modules():
        for name in ("weights_fc", "offset_fc"):
            if hasattr(module, name):
                torch.nn.init.normal_(getattr(module, name).weight, std=0.01)
    _open_map_weights(model)  # likewise the fuser's map weights, which start at zero, for the map encoder
    model.train()
    cfg = model.config
    first = make_batch(cfg, seed=1)
    out = model(ModelInputs.from_batch(first))
    second = dataclasses.replace(make_batch(cfg, seed=2), timestamps_ns=first.timestamps_ns + 500_000_000)
    inputs = ModelInputs.from_batch(second, continues=torch.tensor([True, True]))
    targets = Targets.from_batch(second, cfg)
    dn = make_denoising(targets.boxes, targets.box_labels, cfg.detection, torch.Generator().manual_seed(0))
    out = model(inputs, out.memory, dn=dn)
    losses = total_loss(out, targets, cfg)
    assert set(losses.parts) == {
        "det_cls",
        "det_box",
        "det_quality",
        "det_dn_cls",
        "det_dn_box",
        "map_cls",
        "map_line",
        "depth",
        "perspective",
    }
    assert all(float(v) > 0 for v in losses.parts.values())
    losses.total.backward()
    missing = [
        n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())
    ]
    assert missing == []
    encoder_grads = [p.grad for n, p in model.named_parameters() if n.startswith("map_encoder.")]
    assert encoder_grads and all(g is not None and bool(g.abs().sum() > 0) for g in encoder_grads)


def test_a_model_with_a_prior_starts_as_its_camera_only_twin() -> None:
    """Same seed, same batch with a prior: the same outputs and loss at initialisation, with and without.

    The fuser's map weights start at zero (and get gradients), every other shared weight is drawn alike.
    """
    cfg = preset("tiny")
    batch = make_batch(cfg, seed=3)
    torch.manual_seed(7)
    with_prior = PerceptionModel(cfg).train()
    torch.manual_seed(7)
    camera_only = PerceptionModel(preset("tiny:no-prior")).train()
    shared = dict(camera_only.named_parameters())
    for name, param in with_prior.named_parameters():
        if name in shared and param.shape == shared[name].shape:
            assert torch.equal(param, shared[name]), name
    fuse, twin_fuse = with_prior.fuser.fuse[0], camera_only.fuser.fuse[0]
    assert isinstance(fuse, torch.nn.Conv2d) and isinstance(twin_fuse, torch.nn.Conv2d)
    assert torch.equal(fuse.weight[:, : twin_fuse.in_channels], twin_fuse.weight)
    assert not fuse.weight[:, twin_fuse.in_channels :].any()

    targets = Targets.from_batch(batch, cfg)
    inputs = ModelInputs.from_batch(batch)
    out = with_prior(inputs)
    assert out.map_bev is not None and out.map_bev.abs().sum() > 0  # the prior is read, and weighs nothing
    twin = camera_only(dataclasses.replace(inputs, prior_points=None, prior_mask=None))
    torch.testing.assert_close(out.fused_bev, twin.fused_bev)
    torch.testing.assert_close(out.detection.final.boxes, twin.detection.final.boxes)
    torch.testing.assert_close(out.mapping.final.points_m, twin.mapping.final.points_m)
    loss, twin_loss = total_loss(out, targets, cfg).total, total_loss(twin, targets, cfg).total
    torch.testing.assert_close(loss, twin_loss)
    loss.backward()
    assert fuse.weight.grad is not None and fuse.weight.grad[:, twin_fuse.in_channels :].abs().sum() > 0


def test_bf16_autocast_runs_the_sparse_encoder_in_float32() -> None:
    """spconv has no bfloat16 kernels; under a bf16 autocast the map BEV still comes out, close to fp32."""
    torch.manual_seed(0)
    model = PerceptionModel(preset("tiny"))
    inputs = ModelInputs.from_batch(make_batch(model.config))
    model.eval()
    encoder = model.map_encoder
    assert encoder is not None and inputs.prior_points is not None and inputs.prior_mask is not None
    voxels = encoder.voxelizer(inputs.prior_points, inputs.prior_mask)
    with torch.no_grad():
        reference, dense = encoder(inputs.prior_points, inputs.prior_mask, 2), encoder._encode(voxels)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(inputs).map_bev
            sparse = encoder._encode(voxels)
    # The sparse part runs in float32 under the autocast and gives the float32 result.
    assert sparse.dtype == torch.float32 and float((sparse - dense).norm() / dense.norm()) < 1e-3
    # Only the 1x1 projection to the BEV runs in bfloat16: its error is bounded by the rounding of its
    # inputs (2^-8 each) times the sum of the absolute products. The BEV itself is a ReLU of sums that
    # nearly cancel, so an error relative to its own norm would be meaningless.
    assert out is not None and bool(out.isfinite().all()) and out.abs().sum() > 0
    bound = torch.nn.functional.conv2d(dense.abs(), encoder.to_bev.weight.abs()) * 2.0**-7
    assert bool(((out.float() - reference).abs() <= bound + 1e-6).all())
    assert float((out.float() - reference).abs().max()) > 0  # the projection did run in bfloat16


def test_empty_prior_gives_zero_map_bev_and_no_prior_model_runs(model: PerceptionModel) -> None:
    cfg = model.config
    batch = make_batch(cfg)
    empty = dataclasses.replace(batch, prior_mask=torch.zeros_like(batch.prior_mask))
    model.eval()
    with torch.no_grad():
        out_empty = model(ModelInputs.from_batch(empty))
        out_none = model(
            ModelInputs.from_batch(dataclasses.replace(batch, prior_points=None, prior_mask=None))
        )
        out_full = model(ModelInputs.from_batch(batch))
    assert out_empty.map_bev is not None and not out_empty.map_bev.any()
    torch.testing.assert_close(out_empty.detection.final.boxes, out_none.detection.final.boxes)
    assert out_full.map_bev is not None and out_full.map_bev.abs().sum() > 0
    # Only one sample of the batch has points: the other's map BEV stays exactly zero.
    half = batch.prior_mask.clone()
    half[1] = False
    with torch.no_grad():
        out_half = model(ModelInputs.from_batch(dataclasses.replace(batch, prior_mask=half)))
    assert out_half.map_bev is not None and out_half.map_bev[0].any() and not out_half.map_bev[1].any()

    camera_only = PerceptionModel(preset("tiny:no-prior")).eval()
    assert camera_only.map_encoder is None
    with torch.no_grad():
        out = camera_only(
            ModelInputs.from_batch(dataclasses.replace(batch, prior_points=None, prior_mask=None))
        )
    assert out.map_bev is None and out.detection.final.boxes.shape == (2, cfg.detection.num_anchors, 11)


def test_checkpoint_round_trip(model: PerceptionModel, tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "ckpt" / "model.pt", model)
    # the kernels the weights were made with: a deterministic rerun repeats only on the same ones
    environment = read_checkpoint(path)["environment"]
    assert environment["torch"] == torch.__version__
    assert environment["cpu_capability"] == torch.backends.cpu.get_cpu_capability() != ""
    loaded = load_model(path)
    assert loaded.config == model.config and not loaded.training
    batch = make_batch(model.config, seed=3)
    model.eval()
    with torch.no_grad():
        a = model(ModelInputs.from_batch(batch))
        b = loaded(ModelInputs.from_batch(batch))
    # Same weights; the sparse conv's float summation order may differ between runs (hence the tolerance).
    torch.testing.assert_close(a.detection.final.boxes, b.detection.final.boxes, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(a.mapping.final.points_m, b.mapping.final.points_m, atol=5e-4, rtol=1e-4)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(Exception, match=r"checkpoint|pickle|load"):
        load_model(tmp_path / "junk.pt")


def test_exported_weights_load_as_the_model_to_float16_rounding(
    model: PerceptionModel, tmp_path: Path
) -> None:
    source = save_checkpoint(tmp_path / "full.pt", model, optimizer=torch.optim.AdamW(model.parameters()))
    assert main(["export-weights", "--checkpoint", str(source), "--out", str(tmp_path / "w.pt")]) == 0
    exported = read_checkpoint(tmp_path / "w.pt")
    assert exported["optimizer"] is None and exported["config"] == read_checkpoint(source)["config"]
    assert all(v.dtype != torch.float32 for v in exported["model"].values() if v.is_floating_point())
    loaded = load_model(tmp_path / "w.pt")
    for name, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value, atol=1e-3, rtol=1e-3)
    assert (tmp_path / "w.pt").stat().st_size < 0.6 * source.stat().st_size  # half the bytes per weight
    assert (
        main(["export-weights", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "x")]) == 2
    )
    assert not (tmp_path / "x").exists()


def test_rows_with_and_without_a_prior_start_from_the_same_weights() -> None:
    # An ablation's rows share a seed; they must then differ by the prior alone, not by the heads' draw.
    models = {}
    for variant in ("no-prior", "geometry"):
        torch.manual_seed(7)
        models[variant] = PerceptionModel(preset(f"tiny:{variant}")).state_dict()
    camera, prior = models["no-prior"], models["geometry"]
    shared = [k for k in camera if k in prior and camera[k].shape == prior[k].shape]
    differ = sorted(k for k in shared if not torch.equal(camera[k], prior[k]))
    assert differ == []
    only_prior = {k.split(".")[0] for k in prior if k not in camera}
    assert only_prior == {"map_encoder"}
    assert {k for k in camera if camera[k].shape != prior[k].shape} == {"fuser.fuse.0.weight"}
    # and the seed still decides the weights
    torch.manual_seed(8)
    other = PerceptionModel(preset("tiny:no-prior")).state_dict()
    key = "detection.anchor_encoder.pos.0.weight"
    assert not torch.equal(other[key], camera[key])


def test_every_preset_survives_its_yaml_file(tmp_path: Path) -> None:
    for name in ("paper", "paper-16", "tiny", "tiny-fine", "small", "small:no-prior", "tiny:geometry"):
        path = write_config(preset(name), tmp_path / f"{name.replace(':', '-')}.yaml")
        assert load_config(str(path)) == preset(name)
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    (tmp_path / "typo.yaml").write_text("name: x\nimage_hw: [64, 96]\nbackbon: {}\n")
    (tmp_path / "type.yaml").write_text("name: x\nfpn: {unit_scale: 1}\n")  # an int for a bool
    (tmp_path / "broken.yaml").write_text("grid: [1, 2\n")
    with pytest.raises(InvalidArgument, match=r"is not YAML \(line \d+\)") as err:
        load_config(str(tmp_path / "broken.yaml"))
    assert "\n" not in str(err.value)  # one line for the command line's error
    for bad in ("list.yaml", "typo.yaml", "type.yaml"):
        with pytest.raises(InvalidArgument):
            load_config(str(tmp_path / bad))
