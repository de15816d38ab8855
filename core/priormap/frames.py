"""Column streams: arrays as little-endian `ColumnChunk`s, and the encoded frames of the bulk streams.

Arrays travel in `ColumnChunk`s of at most `CHUNK_BYTES`; a stream starts with a header that declares
every column (name, dtype, width) and the number of points, so the receiver preallocates its arrays and
copies each chunk once (`ColumnAssembler`).

The bulk streams (patches, tiles) skip protobuf's message objects on both ends, which would copy each
payload twice more: the sender encodes frames itself (`column_chunk_frame`, byte-identical to
protobuf's serialization) and the receiver reads the payload as a view of the frame
(`decode_data_frame`) and copies it straight into its preallocated column. Frames in any other valid
protobuf encoding are parsed by protobuf, so the wire contract is unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np
from google.protobuf.message import DecodeError, Message

from priormap.errors import FailedPrecondition, InvalidArgument
from priormap.mapformat import FLAT_COLUMNS
from priormap.typing import NDArrayAny
from priormap.v1 import common_pb2, maptile_pb2

CHUNK_BYTES = 4 << 20
M = TypeVar("M", bound=Message)


# --------------------------------------------------------------- column streams


def column_spec(name: str, array: NDArrayAny) -> common_pb2.ColumnSpec:
    """Declaration of a column array with N rows."""
    width = 1 if array.ndim == 1 else int(math.prod(array.shape[1:]))
    return common_pb2.ColumnSpec(name=name, dtype=array.dtype.name, width=width)


def _le_bytes_view(array: NDArrayAny) -> memoryview:
    """A byte view of the array in little-endian C order (copies only if it must)."""
    if array.dtype.byteorder == ">":
        array = array.astype(array.dtype.newbyteorder("<"))
    return np.ascontiguousarray(array).data.cast("B")


def iter_column_chunks(
    columns: Mapping[str, NDArrayAny], layer_id: str = "", chunk_bytes: int = CHUNK_BYTES
) -> Iterator[common_pb2.ColumnChunk]:
    """Split every column into ColumnChunks in order."""
    for name, array in columns.items():
        view = _le_bytes_view(array)
        for offset in range(0, len(view), chunk_bytes):
            yield common_pb2.ColumnChunk(
                column=name,
                byte_offset=offset,
                data=bytes(view[offset : offset + chunk_bytes]),
                layer_id=layer_id,
            )


class ChunkLike(Protocol):
    """What a receiver needs of a column chunk: a `ColumnChunk` message or a `FrameChunk` view."""

    @property
    def column(self) -> str:
        """Declared column name."""

    @property
    def byte_offset(self) -> int:
        """Where `data` starts in the column's little-endian bytes."""

    @property
    def data(self) -> bytes | memoryview:
        """The bytes."""

    @property
    def layer_id(self) -> str:
        """The layer, in a stream of several."""


class ColumnAssembler:
    """Receives ColumnChunks into preallocated arrays declared by a header; checks completeness.

    Chunks of a column arrive in increasing byte order, interleaved with other columns (a patch
    stream sends layer by layer); an overlap is rejected at once and a gap makes `finish` fail.
    """

    def __init__(self, specs: Iterable[common_pb2.ColumnSpec], point_count: int, what: str) -> None:
        self.what = what
        self.arrays: dict[str, NDArrayAny] = {}
        self._filled: dict[str, int] = {}
        self._end: dict[str, int] = {}
        for spec in specs:
            try:
                dtype = np.dtype(spec.dtype)
            except TypeError as exc:
                raise InvalidArgument(f"columns.{spec.name}.dtype", f"unknown dtype {spec.dtype!r}") from exc
            if spec.width < 0:
                raise InvalidArgument(f"columns.{spec.name}.width", "must be >= 0")
            shape = (point_count,) if spec.name in FLAT_COLUMNS else (point_count, int(spec.width))
            self.arrays[spec.name] = np.empty(shape, dtype=dtype.newbyteorder("<"))
            self._filled[spec.name] = 0
            self._end[spec.name] = 0

    def add(self, chunk: ChunkLike) -> None:
        """Copy one chunk into place."""
        array = self.arrays.get(chunk.column)
        if array is None:
            raise InvalidArgument("data.column", f"undeclared column {chunk.column!r} in {self.what}")
        flat = array.reshape(-1).view(np.uint8)
        end = chunk.byte_offset + len(chunk.data)
        if end > flat.size:
            raise InvalidArgument(
                "data", f"{chunk.column} overflows its declared {flat.size} bytes in {self.what}"
            )
        if chunk.byte_offset < self._end[chunk.column]:
            raise InvalidArgument(
                "data.byte_offset",
                f"{chunk.column} chunk at {chunk.byte_offset} overlaps "
                f"bytes already received (up to {self._end[chunk.column]})",
            )
        flat[chunk.byte_offset : end] = np.frombuffer(chunk.data, dtype=np.uint8)
        self._filled[chunk.column] += len(chunk.data)
        self._end[chunk.column] = end

    def finish(self) -> dict[str, NDArrayAny]:
        """The arrays; raises FailedPrecondition if any byte is missing."""
        for name, array in self.arrays.items():
            if self._filled[name] != array.nbytes:
                raise FailedPrecondition(
                    "data",
                    f"{self.what}: column {name} incomplete ({self._filled[name]}/{array.nbytes} bytes)",
                )
        return self.arrays


# ------------------------------------------------------------ encoded frames


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def column_chunk_frame(
    outer_field: int, column: str, byte_offset: int, payload: memoryview, layer_id: str = ""
) -> bytes:
    """A serialized `PatchChunk`/`TilesChunk` whose `data` (field `outer_field`) is a ColumnChunk.

    Produces exactly the bytes protobuf's SerializeToString would (fields in number order, defaults
    omitted), with a single copy of the payload instead of the two a message object costs. The wire
    contract is unchanged: any protobuf decoder reads these frames.
    """
    name = column.encode()
    head = b""
    if name:
        head += b"\x0a" + _varint(len(name)) + name
    if byte_offset:
        head += b"\x10" + _varint(byte_offset)
    data_head = b"\x1a" + _varint(len(payload)) if len(payload) else b""
    lid = layer_id.encode()
    tail = b"\x22" + _varint(len(lid)) + lid if lid else b""
    inner = len(head) + len(data_head) + len(payload) + len(tail)
    return b"".join((bytes([outer_field << 3 | 2]) + _varint(inner) + head + data_head, payload, tail))


def iter_column_frames(
    outer_field: int,
    columns: Mapping[str, NDArrayAny],
    base_offsets: Mapping[str, int],
    layer_id: str = "",
    chunk_bytes: int = CHUNK_BYTES,
) -> Iterator[bytes]:
    """Encoded ColumnChunk frames of every column, starting at `base_offsets[column]` bytes."""
    for name, array in columns.items():
        view = _le_bytes_view(array)
        base = base_offsets.get(name, 0)
        for offset in range(0, len(view), chunk_bytes):
            yield column_chunk_frame(
                outer_field, name, base + offset, view[offset : offset + chunk_bytes], layer_id
            )


PATCH_DATA_FIELD = maptile_pb2.PatchChunk.DESCRIPTOR.fields_by_name["data"].number
TILES_DATA_FIELD = maptile_pb2.TilesChunk.DESCRIPTOR.fields_by_name["data"].number
# ColumnChunk field number -> protobuf wire type (0 varint, 2 length-delimited)
_CHUNK_WIRE_TYPES = {1: 2, 2: 0, 3: 2, 4: 2}


@dataclass(frozen=True)
class FrameChunk:
    """A ColumnChunk read from its encoded frame: `data` is a view of the frame's bytes, not a copy."""

    column: str
    byte_offset: int
    data: memoryview
    layer_id: str


class _NotPlain(Exception):
    """The frame is valid protobuf, perhaps, but not in the plain encoding `decode_data_frame` reads."""


def _read_varint(view: memoryview, pos: int) -> tuple[int, int]:
    """(value, position after it) of the varint at `pos`."""
    value = shift = 0
    while pos < len(view) and shift < 64:
        byte = view[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            if value >> 64:
                raise _NotPlain
            return value, pos
        shift += 7
    raise _NotPlain


def decode_data_frame(frame: bytes | memoryview, outer_field: int) -> FrameChunk | None:
    """The ColumnChunk of a serialized `PatchChunk`/`TilesChunk`, its payload a view into `frame`.

    Reads the encoding senders produce (`column_chunk_frame` and protobuf's own): the chunk as the
    frame's only field, each of its fields at most once and no unknown field. For anything else (a
    header, a repeated or unknown field, a truncated frame) it returns None and the caller parses the
    frame with protobuf, so every valid frame decodes as protobuf would decode it.
    """
    view = memoryview(frame).cast("B")
    try:
        tag, pos = _read_varint(view, 0)
        length, pos = _read_varint(view, pos)
        if tag != (outer_field << 3 | 2) or pos + length != len(view):
            return None
        seen: set[int] = set()
        parts: dict[int, memoryview] = {}
        byte_offset = 0
        while pos < len(view):
            key, pos = _read_varint(view, pos)
            number = key >> 3
            if _CHUNK_WIRE_TYPES.get(number) != key & 7 or number in seen:
                return None
            seen.add(number)
            value, pos = _read_varint(view, pos)
            if number == 2:
                byte_offset = value
            elif pos + value > len(view):
                return None
            else:
                parts[number] = view[pos : pos + value]
                pos += value
        empty = view[:0]
        column, layer_id = bytes(parts.get(1, empty)).decode(), bytes(parts.get(4, empty)).decode()
        return FrameChunk(column, byte_offset, parts.get(3, empty), layer_id)
    except (_NotPlain, UnicodeDecodeError):
        return None


def parse_frame(message_type: type[M], frame: bytes | memoryview, stream: str) -> M:
    """A stream's frame parsed by protobuf; undecodable bytes are FailedPrecondition (the sender is wrong)."""
    message = message_type()
    try:
        message.ParseFromString(bytes(frame))
    except DecodeError as exc:
        raise FailedPrecondition(
            "stream", f"undecodable {message_type.__name__} in a {stream} ({exc})"
        ) from exc
    return message
