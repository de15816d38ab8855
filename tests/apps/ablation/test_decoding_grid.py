"""The grid of box decodings a sweep scores, and the directory names that keep its predictions apart."""

from __future__ import annotations

import pytest

from priormap.errors import InvalidArgument
from priormap_apps.ablation.decoding import decoding_grid, decoding_name
from priormap_perception.model.decode import BoxDecoding


def test_every_combination_once_with_sparsedrive_first() -> None:
    grid = decoding_grid([0.0, 1.0], [2.0, 0.0], [1.5, 0.0], votes=[1.0, 0.0])
    assert len(grid) == 16 and grid[0] == BoxDecoding()
    assert len({decoding_name(d) for d in grid}) == 16
    assert BoxDecoding(1.0, 2.0, 1.5, 0, 0.0, 1.0) in grid
    assert decoding_grid([1.0], [2.0], [0.0])[0] == BoxDecoding(nms_radius_m=2.0)  # no SparseDrive: as given


def test_names_say_only_what_a_decoding_sets() -> None:
    assert decoding_name(BoxDecoding()) == "power1-radius0-scale0"
    decoding = BoxDecoding(nms_radius_m=2, nms_size_scale=1.5, max_boxes=300, fuse_centers=1, vote=0.5)
    named = decoding_name(decoding)
    assert named == "power1-radius2-scale1.5-boxes300-fuse1-vote0.5"


@pytest.mark.parametrize("axis", ["fuse_centers", "votes"])
def test_a_repeated_or_refused_value_is_an_error(axis: str) -> None:
    with pytest.raises(InvalidArgument):
        decoding_grid([1.0], [2.0], [0.0], **{axis: [0.5, 0.5]})
    with pytest.raises(InvalidArgument):
        decoding_grid([1.0], [2.0], [0.0], **{axis: [1.5]})
