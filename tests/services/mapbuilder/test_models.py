"""Model backends: the Pi3X adapter against a stand-in with the official contract, DINOv3 on a tiny
random-weight configuration of the real `transformers` classes; both loaded from local files."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from priormap.errors import FailedPrecondition, InvalidArgument
from priormap_mapbuilder.backends import make_features
from priormap_mapbuilder.drive import Drive, DriveConfig
from priormap_mapbuilder.features.dinov3 import Dinov3Config, Dinov3Features
from priormap_mapbuilder.pca import PcaStore
from priormap_mapbuilder.pipeline import BuildConfig, TraversalBuilder, chunk_scale
from priormap_mapbuilder.reconstruction.oracle import OracleBackend
from priormap_mapbuilder.reconstruction.pi3x import Pi3XBackend

STANDIN = Path(__file__).parent / "pi3_standin"
# The portrait front camera and a landscape one: the adapter must resize both to one size and back.
CAMS = ("ring_front_center", "ring_front_left")


@pytest.fixture
def standin_weights(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.syspath_prepend(str(STANDIN))
    for name in [m for m in sys.modules if m == "pi3" or m.startswith("pi3.")]:
        monkeypatch.delitem(sys.modules, name)
    from pi3.models.pi3x import Pi3X  # type: ignore[import-not-found]  # the stand-in, on sys.path only here
    from safetensors.torch import save_file

    model = Pi3X()
    with torch.no_grad():
        model.depth_m.fill_(7.0)
        model.scale.fill_(2.5)
    path = tmp_path / "pi3x"
    path.mkdir()
    save_file(model.state_dict(), str(path / "model.safetensors"))
    return path


def test_pi3x_adapter_honours_the_contract_and_scale_is_recovered(
    standin_weights: Path, log_dirs: list[Path]
) -> None:
    backend = Pi3XBackend.from_weights(standin_weights)
    drive = Drive(log_dirs[0], DriveConfig(cameras=CAMS, frames_per_chunk=3, max_frames=3))
    chunk = next(drive.chunks())
    recon = backend.reconstruct(chunk)
    model: Any = backend.model
    call = model.calls[-1]
    _, v, _, h, w = call["shape"]
    assert v == 6 and h % 14 == 0 and w % 14 == 0
    # intrinsics follow the per-view resize (portrait views are squeezed into the common size)
    k_in = call["intrinsics"][0]
    for i, view in enumerate(chunk.views):
        assert float(k_in[i, 0, 0]) == pytest.approx(
            view.intrinsics.fx_px * w / view.intrinsics.width_px, rel=1e-5
        )
        assert float(k_in[i, 1, 2]) == pytest.approx(
            view.intrinsics.cy_px * h / view.intrinsics.height_px, rel=1e-5
        )
        assert recon.local_points_m[i].shape == (*view.size_hw, 3)  # back at the view's own size
    alpha = chunk_scale(recon, chunk)
    assert alpha is not None and alpha == pytest.approx(2.5, rel=1e-5)
    for points, conf in zip(recon.local_points_m, recon.confidence, strict=True):
        np.testing.assert_allclose(points[..., 2] * alpha, 7.0, rtol=1e-5)
        np.testing.assert_allclose(conf, 1 / (1 + np.exp(-3.0)), rtol=1e-5)
    built = TraversalBuilder(backend, make_features("none")).build(drive)
    assert (
        built.counts.kept_confidence == built.counts.points_in and built.meta.reconstruction_backend == "pi3x"
    )


def test_pi3x_missing_package_or_weights_is_a_clear_error(tmp_path: Path, standin_weights: Path) -> None:
    with pytest.raises(Exception, match="not found"):
        Pi3XBackend.from_weights(tmp_path / "nothing")
    (tmp_path / "bad").mkdir()
    from safetensors.torch import save_file

    save_file({"depth_m": torch.tensor(1.0)}, str(tmp_path / "bad" / "model.safetensors"))
    with pytest.raises(InvalidArgument, match="lacks"):
        Pi3XBackend.from_weights(tmp_path / "bad")


def test_pi3x_without_the_package(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for name in [m for m in sys.modules if m.startswith("pi3.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "pi3", None)  # import pi3 raises ImportError
    with pytest.raises(FailedPrecondition, match="pip install"):
        Pi3XBackend.from_weights(tmp_path)


@pytest.fixture(scope="module")
def tiny_dinov3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    torch.manual_seed(0)
    config = DINOv3ViTConfig(
        hidden_size=96,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=128,
        num_register_tokens=4,
        patch_size=16,
    )
    path = tmp_path_factory.mktemp("dinov3") / "tiny"
    DINOv3ViTModel(config).save_pretrained(str(path))
    return path


def test_dinov3_dense_features_from_a_local_tiny_model(tiny_dinov3: Path, log_dirs: list[Path]) -> None:
    features = Dinov3Features.from_pretrained(tiny_dinov3, Dinov3Config(short_side_px=64, scales=(1.0, 1.5)))
    assert features.dim == 96
    drive = Drive(log_dirs[0], DriveConfig(cameras=CAMS, frames_per_chunk=1, max_frames=1))
    view = next(drive.chunks()).views[1]
    fmap = features.extract(view)
    assert fmap is not None
    rows = np.array([0, 10, 10, view.size_hw[0] - 1])
    cols = np.array([0, 20, 20, view.size_hw[1] - 1])
    f = fmap.sample(rows, cols)
    assert f.shape == (4, 96) and np.all(np.isfinite(f))
    np.testing.assert_array_equal(f[1], f[2])
    assert not np.allclose(f[0], f[3])  # different pixels, different features
    with pytest.raises(Exception, match=r"config\.json"):
        Dinov3Features.from_pretrained(tiny_dinov3.parent / "absent")


def test_dinov3_pipeline_fits_stores_and_reuses_a_pca_basis(
    tiny_dinov3: Path, log_dirs: list[Path], tmp_path: Path
) -> None:
    features = Dinov3Features.from_pretrained(tiny_dinov3, Dinov3Config(short_side_px=48, scales=(1.0,)))
    store = PcaStore(tmp_path / "pca")
    drive = Drive(log_dirs[0], DriveConfig(cameras=CAMS[1:], frames_per_chunk=2, max_frames=4))
    built = TraversalBuilder(OracleBackend(), features, BuildConfig(pca_fit_points=3000), store).build(drive)
    version = built.meta.pca_basis_version
    assert version.startswith("dinov3-96to64-") and store.path(version).is_file()
    assert built.meta.feature_backend == "dinov3"
    desc = np.concatenate([p.descriptor for p in built.layers.values()]).astype(np.float32)
    assert desc.shape[1] == 64 and np.abs(desc).sum() > 0
    again = TraversalBuilder(OracleBackend(), features, BuildConfig(), store).build(drive)
    assert again.meta.pca_basis_version == version  # the map keeps one basis
