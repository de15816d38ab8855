"""Patches as Arrow record batches: the codec of the Arrow Flight bulk path (needs pyarrow).

A Flight `DoGet` of a patch carries the gRPC stream's `PatchHeader`, serialized, in the schema's
metadata (`PATCH_HEADER_KEY`), then one record batch per layer (rows in patch order). A column of width
1 that the wire declares flat (`confidence`, the per-voxel counts and times) is a primitive Arrow array;
every other column is a fixed-size list of its width (`xyz_ego` float32[3], `rgb` uint8[3], `descriptor`
float16[D]). Batches wrap the cropped numpy arrays without a copy; the receiver copies each column once,
into arrays preallocated from the header, and checks what it received like the gRPC path does
(`priormap.frames.ColumnAssembler`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa

from priormap import frames, wire
from priormap.errors import FailedPrecondition
from priormap.mapformat import FLAT_COLUMNS
from priormap.retrieval import Patch, PatchPlan
from priormap.typing import NDArrayAny
from priormap.v1 import common_pb2, maptile_pb2

PATCH_HEADER_KEY = b"priormap.patch_header"
# Rows of one record batch at most, in bytes (a layer larger than this, or a merged patch, is sliced).
BATCH_BYTES = 16 << 20


def arrow_type(spec: common_pb2.ColumnSpec) -> pa.DataType:
    """The Arrow type of a declared column."""
    value = pa.from_numpy_dtype(np.dtype(spec.dtype))
    return value if spec.name in FLAT_COLUMNS else pa.list_(value, int(spec.width))


def patch_schema(header: maptile_pb2.PatchHeader) -> pa.Schema:
    """The stream's schema: the declared columns, with the serialized header as metadata."""
    fields = [pa.field(spec.name, arrow_type(spec), nullable=False) for spec in header.columns]
    return pa.schema(fields, metadata={PATCH_HEADER_KEY: header.SerializeToString()})


def _arrow_array(array: NDArrayAny, kind: pa.DataType) -> pa.Array:
    """A numpy column as an Arrow array over the same memory (no copy)."""
    data = np.ascontiguousarray(array)
    if data.dtype.byteorder == ">":
        data = data.astype(data.dtype.newbyteorder("<"))
    if isinstance(kind, pa.FixedSizeListType):  # (also of width 0, which from_arrays refuses)
        values = pa.Array.from_buffers(kind.value_type, data.size, [None, pa.py_buffer(data)])
        return pa.Array.from_buffers(kind, data.shape[0], [None], children=[values])
    return pa.Array.from_buffers(kind, data.shape[0], [None, pa.py_buffer(data)])


def record_batches(schema: pa.Schema, columns: Mapping[str, NDArrayAny]) -> Iterator[pa.RecordBatch]:
    """Rows of the patch as record batches of at most `BATCH_BYTES`, in the schema's column order."""
    arrays = [_arrow_array(columns[f.name], f.type) for f in schema]
    rows = len(arrays[0]) if arrays else 0
    per_row = sum(int(columns[f.name].nbytes) for f in schema) // max(rows, 1)
    step = max(1, BATCH_BYTES // max(per_row, 1))
    batch = pa.RecordBatch.from_arrays(arrays, schema=schema)
    for start in range(0, rows, step):
        yield batch.slice(start, step)


def plan_batches(plan: PatchPlan, schema: pa.Schema) -> Iterator[pa.RecordBatch]:
    """A planned patch's record batches, each layer cropped as the previous ones are sent."""
    for _, cols in plan.iter_layers():
        yield from record_batches(schema, cols)


def _column_bytes(array: pa.Array, spec: common_pb2.ColumnSpec) -> memoryview:
    """The little-endian bytes of a received column, a view of the Arrow buffer."""
    if array.null_count:
        raise FailedPrecondition("stream", f"column {spec.name} has null values")
    values = array.flatten() if isinstance(array, pa.FixedSizeListArray) else array
    data = values.buffers()[1]
    itemsize = np.dtype(spec.dtype).itemsize
    start = values.offset * itemsize
    if data is None:
        return memoryview(b"")
    return memoryview(data).cast("B")[start : start + len(values) * itemsize]


def patch_from_batches(schema: pa.Schema, batches: Iterable[pa.RecordBatch]) -> Patch:
    """Reassemble a patch from a Flight stream's schema and record batches (client side)."""
    raw = (schema.metadata or {}).get(PATCH_HEADER_KEY)
    if raw is None:
        raise FailedPrecondition("stream", "a Flight patch stream without its header")
    header = frames.parse_frame(maptile_pb2.PatchHeader, raw, "Flight patch stream")
    assembler = frames.ColumnAssembler(header.columns, int(header.point_count), "patch")
    expected = patch_schema(header)
    if not schema.remove_metadata().equals(expected.remove_metadata()):
        raise FailedPrecondition("stream", f"schema {schema.remove_metadata()} is not the one declared")
    sizes = {spec.name: wire.row_bytes(spec) for spec in header.columns}
    specs: Sequence[common_pb2.ColumnSpec] = list(header.columns)
    rows = 0
    for batch in batches:
        for index, spec in enumerate(specs):
            data = _column_bytes(batch.column(index), spec)
            assembler.add(frames.FrameChunk(spec.name, rows * sizes[spec.name], data, ""))
        rows += batch.num_rows
    return wire.patch_from_header(header, assembler.finish())
