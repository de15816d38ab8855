"""The map builder's backends by name: each builds, and bad names or missing weights are refused clearly."""

from __future__ import annotations

import pytest

from priormap.errors import InvalidArgument
from priormap_mapbuilder.backends import (
    FEATURE_BACKENDS,
    RECONSTRUCTION_BACKENDS,
    make_features,
    make_reconstruction,
)
from priormap_mapbuilder.builder import IngestOptions


@pytest.mark.parametrize("name", ["planesweep", "oracle"])
def test_weight_free_reconstruction_backends_build(name: str) -> None:
    assert name in RECONSTRUCTION_BACKENDS
    assert make_reconstruction(name) is not None


@pytest.mark.parametrize(("name", "dim"), [("none", 0), ("oracle-semantic", None)])
def test_weight_free_feature_backends_build(name: str, dim: int | None) -> None:
    backend = make_features(name)
    assert name in FEATURE_BACKENDS and backend.name == name
    assert dim is None or backend.dim == dim


def test_model_backends_need_local_weights_and_names_must_be_known() -> None:
    with pytest.raises(InvalidArgument, match="pi3x_weights"):
        make_reconstruction("pi3x")
    with pytest.raises(InvalidArgument, match=r"features\.weights"):
        make_features("dinov3")
    with pytest.raises(InvalidArgument, match="backend"):
        make_reconstruction("nerf")
    with pytest.raises(InvalidArgument, match="features"):
        make_features("clip")
    with pytest.raises(InvalidArgument):
        IngestOptions(features="clip")  # the job's options are checked against the same names
