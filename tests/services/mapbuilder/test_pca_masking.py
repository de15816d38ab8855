from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from priormap.errors import InvalidArgument, NotFound
from priormap.geometry import PinholeIntrinsics
from priormap_mapbuilder.masking import box_mask
from priormap_mapbuilder.pca import PcaStore, fit_pca
from priormap_mapbuilder.pipeline import BuildConfig

K = PinholeIntrinsics(fx_px=50.0, fy_px=50.0, cx_px=32.0, cy_px=24.0, width_px=64, height_px=48)


def _box(center: tuple[float, float, float], size: float) -> np.ndarray:
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    return (np.array(center) + signs * size / 2)[None]  # (1, 8, 3)


def test_box_in_front_masks_its_projection_only() -> None:
    mask = box_mask(_box((0.0, 0.0, 10.0), 2.0), K)
    # A 2 m cube at 10 m spans about +-5 px (front face at 9 m: +-5.6 px) around the principal point.
    assert mask[24, 32] and mask[24, 36] and not mask[24, 40] and not mask[5, 5]
    assert 80 < mask.sum() < 160


def test_box_behind_camera_masks_nothing_and_straddling_box_is_clipped() -> None:
    assert not box_mask(_box((0.0, 0.0, -5.0), 2.0), K).any()
    straddle = box_mask(_box((0.0, 0.0, 0.5), 4.0), K)  # camera inside the box: everything is covered
    assert straddle.all()


def test_a_margin_grows_the_mask_by_as_many_pixels_on_every_side() -> None:
    """Stereo windows straddling an object's edge take its depth: the pixels next to it go too."""
    box = _box((0.0, 0.0, 10.0), 2.0)
    bare, grown = box_mask(box, K), box_mask(box, K, margin_px=3)
    assert np.array_equal(box_mask(box, K, margin_px=0), bare)
    rows, cols = np.nonzero(bare)
    for r, c in ((rows.min(), cols.min()), (rows.max(), cols.max())):  # corners of the bare mask
        assert grown[r - 3 if r == rows.min() else r + 3, c - 3 if c == cols.min() else c + 3]
    chessboard = ndimage.distance_transform_cdt(~bare, metric="chessboard")  # pixels from the bare mask
    assert np.array_equal(grown, chessboard <= 3) and not grown.all()
    with pytest.raises(InvalidArgument, match="dynamic_margin_px"):
        BuildConfig(dynamic_margin_px=-1)


def test_pca_recovers_the_dominant_subspace_and_round_trips(tmp_path) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    basis_true = np.linalg.qr(rng.normal(size=(32, 4)))[0].T  # (4, 32)
    features = (rng.normal(size=(5000, 4)) * [10, 8, 6, 4]) @ basis_true + rng.normal(size=(5000, 32)) * 0.05
    basis = fit_pca(features.astype(np.float32), 4, "dinov3")
    overlap = np.linalg.svd(basis.components @ basis_true.T, compute_uv=False)
    assert overlap.min() > 0.999
    assert basis.version.startswith("dinov3-32to4-")
    store = PcaStore(tmp_path / "pca")
    store.save(basis)
    again = store.current("dinov3")
    assert again is not None and again.version == basis.version
    np.testing.assert_array_equal(again.components, basis.components)
    x = features[:10].astype(np.float32)
    np.testing.assert_allclose(again.project(x), basis.project(x))
    assert fit_pca(features.astype(np.float32), 4, "dinov3").version == basis.version  # deterministic


def test_pca_store_rejects_bad_versions_and_corrupt_files(tmp_path) -> None:  # type: ignore[no-untyped-def]
    store = PcaStore(tmp_path)
    with pytest.raises(InvalidArgument):
        store.path("../../etc/passwd")
    with pytest.raises(NotFound):
        store.load("dinov3-384to64-0123456789ab")
    basis = fit_pca(np.random.default_rng(1).normal(size=(100, 8)).astype(np.float32), 2, "dinov3")
    path = store.save(basis)
    with np.load(path) as data:
        arrays = dict(data)
    arrays["components"] = arrays["components"] * 2
    np.savez(path, **arrays)
    with pytest.raises(InvalidArgument, match="corrupt"):
        store.load(basis.version)
