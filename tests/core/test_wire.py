"""Wire codecs: encoded frames equal protobuf's own serialization; streams reassemble exactly."""

from __future__ import annotations

import numpy as np
import pytest

from priormap import frames, wire
from priormap.errors import FailedPrecondition, InvalidArgument
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.retrieval import Patch
from priormap.v1 import common_pb2, maptile_pb2


@pytest.mark.parametrize("offset", [0, 1, 127, 128, 300, 2**35 + 7])
@pytest.mark.parametrize("size", [0, 1, 200, 70_000])
@pytest.mark.parametrize("layer_id", ["", "abc123"])
def test_frames_are_byte_identical_to_protobuf(offset, size, layer_id):
    payload = np.random.default_rng(size).bytes(size)
    for outer, cls in (
        (frames.PATCH_DATA_FIELD, maptile_pb2.PatchChunk),
        (frames.TILES_DATA_FIELD, maptile_pb2.TilesChunk),
    ):
        expected = cls(
            data=common_pb2.ColumnChunk(
                column="descriptor", byte_offset=offset, data=payload, layer_id=layer_id
            )
        ).SerializeToString()
        assert (
            frames.column_chunk_frame(outer, "descriptor", offset, memoryview(payload), layer_id) == expected
        )


def test_assembler_rejects_overlaps_and_gaps():
    spec = [common_pb2.ColumnSpec(name="rgb", dtype="uint8", width=3)]
    asm = frames.ColumnAssembler(spec, 4, "test")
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


def test_intrinsics_round_trip_and_validation():
    intrinsics = PinholeIntrinsics(fx_px=80.5, fy_px=81.0, cx_px=48.25, cy_px=32.0, width_px=96, height_px=64)
    assert wire.intrinsics_from_proto(wire.intrinsics_to_proto(intrinsics), "k") == intrinsics
    bad = wire.intrinsics_to_proto(intrinsics)
    bad.width_px = 0
    with pytest.raises(InvalidArgument) as err:
        wire.intrinsics_from_proto(bad, "cameras[ring_front_center].intrinsics")
    assert err.value.field == "cameras[ring_front_center].intrinsics.width_px"


@pytest.mark.parametrize("offset", [0, 1, 300, 2**35 + 7])
@pytest.mark.parametrize("size", [0, 1, 70_000])
@pytest.mark.parametrize("layer_id", ["", "abc123"])
def test_data_frames_decode_as_views_equal_to_protobuf(offset, size, layer_id):
    payload = np.random.default_rng(size).bytes(size)
    for outer, cls in (
        (frames.PATCH_DATA_FIELD, maptile_pb2.PatchChunk),
        (frames.TILES_DATA_FIELD, maptile_pb2.TilesChunk),
    ):
        frame = frames.column_chunk_frame(outer, "descriptor", offset, memoryview(payload), layer_id)
        chunk = frames.decode_data_frame(frame, outer)
        expected = cls.FromString(frame).data
        assert chunk is not None
        assert (chunk.column, chunk.byte_offset, chunk.layer_id) == (
            expected.column,
            expected.byte_offset,
            expected.layer_id,
        )
        assert bytes(chunk.data) == expected.data
        assert isinstance(chunk.data, memoryview) and chunk.data.obj is frame  # a view, not a copy


def _encoded(fields):
    """A PatchChunk with `data` = the given (number, wire type, value) fields, in that order."""
    inner = b""
    for number, wire_type, value in fields:
        inner += frames._varint(number << 3 | wire_type)
        inner += frames._varint(value) if wire_type == 0 else frames._varint(len(value)) + value
    return bytes([frames.PATCH_DATA_FIELD << 3 | 2]) + frames._varint(len(inner)) + inner


def test_other_valid_encodings_decode_as_protobuf_does():
    reordered = _encoded([(3, 2, b"\x01\x02"), (2, 0, 6), (1, 2, b"rgb")])
    chunk = frames.decode_data_frame(reordered, frames.PATCH_DATA_FIELD)
    assert chunk is not None
    assert (chunk.column, chunk.byte_offset, bytes(chunk.data)) == ("rgb", 6, b"\x01\x02")
    others = [
        _encoded([(1, 2, b"rgb"), (3, 2, b"\x01"), (3, 2, b"\x02")]),  # repeated: the last one wins
        _encoded([(1, 2, b"rgb"), (9, 0, 5), (3, 2, b"\x01")]),  # an unknown field
        _encoded([(1, 2, b"rgb"), (2, 2, b"\x05")]),  # a known field with another wire type
        maptile_pb2.PatchChunk(header=maptile_pb2.PatchHeader(point_count=3)).SerializeToString(),
        _encoded([(1, 2, b"rgb")]) * 2,  # two data fields: protobuf merges them
    ]
    for frame in others:
        assert frames.decode_data_frame(frame, frames.PATCH_DATA_FIELD) is None
        maptile_pb2.PatchChunk.FromString(frame)  # valid protobuf all the same
    for broken in (b"", b"\x12", b"\x12\x05\x0a\x03rg", _encoded([(1, 2, b"\xff\xfe")])):
        assert frames.decode_data_frame(broken, frames.PATCH_DATA_FIELD) is None


def _patch(n=5, d=4):
    rng = np.random.default_rng(n)
    return Patch(
        {
            "xyz_ego": rng.normal(size=(n, 3)).astype(np.float32),
            "confidence": rng.random(n).astype(np.float16),
            "rgb": rng.integers(0, 255, (n, 3), dtype=np.uint8),
            "descriptor": rng.normal(size=(n, d)).astype(np.float16),
        },
        excluded_traversal_ids=("t-1",),
        tiles_considered=2,
    )


def _same(a, b):
    assert a.columns.keys() == b.columns.keys()
    for name, values in a.columns.items():
        assert values.dtype == b.columns[name].dtype and np.array_equal(values, b.columns[name]), name
    assert (a.merged, a.excluded_traversal_ids, a.tiles_considered) == (
        b.merged,
        b.excluded_traversal_ids,
        b.tiles_considered,
    )


def test_patch_frames_reassemble_exactly_whatever_their_encoding():
    patch = _patch()
    frames = list(wire.patch_frames(patch, chunk_bytes=7))
    _same(wire.patch_from_frames(frames), patch)
    _same(wire.patch_from_chunks(maptile_pb2.PatchChunk.FromString(f) for f in frames), patch)
    # The same chunks as protobuf's messages would be re-encoded by another sender: same patch.
    reencoded = [frames[0]] + [
        _encoded([(3, 2, c.data.data), (1, 2, c.data.column.encode()), (2, 0, c.data.byte_offset)])
        for c in (maptile_pb2.PatchChunk.FromString(f) for f in frames[1:])
    ]
    _same(wire.patch_from_frames(reencoded), patch)


def test_patch_frames_refuse_a_bad_stream():
    frames = list(wire.patch_frames(_patch(), chunk_bytes=7))
    with pytest.raises(FailedPrecondition):
        wire.patch_from_frames(frames[1:])  # no header
    with pytest.raises(FailedPrecondition):
        wire.patch_from_frames([frames[0], frames[0]])  # a second header
    with pytest.raises(FailedPrecondition):
        wire.patch_from_frames([frames[0], b"\x12\x05\x0a\x03rg"])  # undecodable
    with pytest.raises(FailedPrecondition):
        wire.patch_from_frames(frames[:-1])  # a missing chunk
    with pytest.raises(InvalidArgument):
        wire.patch_from_frames([*frames, frames[-1]])  # a chunk twice
