"""The perception service's settings refuse what the map-tile service would refuse in every query."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from priormap.errors import InvalidArgument
from priormap.geometry import SE3
from priormap.retrieval import PatchQuery
from priormap_perception.prior import PatchOptions
from priormap_perception.serving.settings import load_settings


@pytest.mark.parametrize("edge", [0.001, -0.2, 10.5, float("nan"), float("inf")])
def test_a_merge_edge_no_query_may_carry_is_refused_at_start(edge: float) -> None:
    with pytest.raises(ValidationError, match="prior_merge_voxel_m"):
        load_settings(prior_merge_voxel_m=edge)
    with pytest.raises(InvalidArgument, match="merge_voxel_m"):
        PatchOptions(merge_voxel_m=edge)
    with pytest.raises(InvalidArgument, match="merge_voxel_m"):
        PatchQuery(city="PIT", city_T_ego=SE3.identity(), range_m=30.0, merge_voxel_m=edge)


@pytest.mark.parametrize("edge", [0.0, 0.01, 0.8, 10.0])
def test_a_merge_edge_a_query_may_carry_is_kept(edge: float) -> None:
    assert load_settings(prior_merge_voxel_m=edge).prior_merge_voxel_m == edge
    assert PatchOptions(merge_voxel_m=edge).merge_voxel_m == edge
