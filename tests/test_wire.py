"""Wire codecs: encoded frames equal protobuf's own serialization; streams reassemble exactly."""

from __future__ import annotations

import numpy as np
import pytest

from priormap import wire
from priormap.errors import FailedPrecondition, InvalidArgument
from priormap.geometry import SE3
from priormap.v1 import common_pb2, maptile_pb2


@pytest.mark.parametrize("offset", [0, 1, 127, 128, 300, 2**35 + 7])
@pytest.mark.parametrize("size", [0, 1, 200, 70_000])
@pytest.mark.parametrize("layer_id", ["", "abc123"])
def test_frames_are_byte_identical_to_protobuf(offset, size, layer_id):
    payload = np.random.default_rng(size).bytes(size)
    for outer, cls in (
        (wire.PATCH_DATA_FIELD, maptile_pb2.PatchChunk),
        (wire.TILES_DATA_FIELD, maptile_pb2.TilesChunk),
    ):
        expected = cls(
            data=common_pb2.ColumnChunk(
                column="descriptor", byte_offset=offset, data=payload, layer_id=layer_id
            )
        ).SerializeToString()
        assert wire.column_chunk_frame(outer, "descriptor", offset, memoryview(payload), layer_id) == expected


def test_assembler_rejects_overlaps_and_gaps():
    spec = [common_pb2.ColumnSpec(name="rgb", dtype="uint8", width=3)]
    asm = wire.ColumnAssembler(spec, 4, "test")
    asm.add(common_pb2.ColumnChunk(column="rgb", byte_offset=0, data=b"\x01" * 6))
    with pytest.raises(InvalidArgument):
        asm.add(common_pb2.ColumnChunk(column="rgb", byte_offset=3, data=b"\x02" * 3))
    with pytest.raises(FailedPrecondition):
        asm.finish()
    with pytest.raises(InvalidArgument):
        asm.add(common_pb2.ColumnChunk(column="rgb", byte_offset=9, data=b"\x02" * 6))
    with pytest.raises(InvalidArgument):
        asm.add(common_pb2.ColumnChunk(column="xyz", byte_offset=0, data=b"\x02"))


def test_pose_round_trip_and_validation():
    pose = SE3.from_yaw(0.3, np.array([1.0, -2.0, 3.0]))
    back = wire.se3_from_proto(wire.se3_to_proto(pose), "p")
    assert np.array_equal(back.rotation, pose.rotation) and np.array_equal(back.translation, pose.translation)
    bad = wire.se3_to_proto(pose)
    del bad.translation_m[:]
    with pytest.raises(InvalidArgument) as err:
        wire.se3_from_proto(bad, "city_T_ego")
    assert err.value.field == "city_T_ego.translation_m"
