"""Layers arriving in chunks: buffers that grow with the bytes received, under one byte budget.

A header only declares sizes; memory is taken as data arrives and counted against the budget of
the whole server (`upload_buffer_bytes`), so idle or slow uploads cost what they sent, and a layer
that could never fit is refused at its header with RESOURCE_EXHAUSTED.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from priormap.errors import FailedPrecondition, InvalidArgument, ResourceExhausted
from priormap.mapformat import STORED_COLUMNS, LayerPoints, TileKey, column_specs
from priormap.typing import NDArrayAny


class UploadBudget:
    """Bytes of layer data buffered over all uploads in progress; thread-safe."""

    def __init__(self, capacity_bytes: int) -> None:
        self.capacity_bytes = capacity_bytes
        self._used = 0
        self._lock = threading.Lock()

    @property
    def used_bytes(self) -> int:
        """Bytes held now."""
        return self._used

    def take(self, nbytes: int) -> None:
        """Reserve `nbytes`, or raise ResourceExhausted when the budget has no room."""
        with self._lock:
            if self._used + nbytes > self.capacity_bytes:
                raise ResourceExhausted(
                    "data",
                    f"uploads in progress buffer {self._used} bytes; {nbytes} more exceed the "
                    f"server's budget of {self.capacity_bytes} (retry later)",
                )
            self._used += nbytes

    def give(self, nbytes: int) -> None:
        """Return bytes taken earlier."""
        with self._lock:
            self._used -= nbytes


class UploadState(Enum):
    """Where an upload stands; only OPEN accepts data."""

    OPEN = "open"
    WRITTEN = "written"  # its layer is in the session
    CANCELLED = "cancelled"  # its stream broke: the session is as if it had never started


@dataclass(eq=False)
class LayerUpload:
    """A layer arriving in chunks; becomes a layer only when every declared byte has arrived."""

    session_id: str
    tile: TileKey
    point_count: int
    descriptor_dim: int
    budget: UploadBudget
    state: UploadState = UploadState.OPEN
    layer_id: str = ""  # set once its layer is in the session
    answered: bool = False  # the transport handed the writer its layer id
    buffers: dict[str, bytearray] = field(default_factory=dict)
    expected: dict[str, int] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        for name, (dtype, width) in column_specs(self.descriptor_dim).items():
            self.buffers[name] = bytearray()
            self.expected[name] = self.point_count * width * dtype.itemsize

    @property
    def declared_bytes(self) -> int:
        """Bytes the header declared over all columns."""
        return sum(self.expected.values())

    def write(self, column: str, byte_offset: int, data: bytes | memoryview) -> None:
        """Append a chunk; chunks of a column arrive in order."""
        if column not in self.expected:
            raise InvalidArgument(
                "column", f"unknown column {column!r}; expected one of {', '.join(STORED_COLUMNS)}"
            )
        with self._lock:
            if self.state is not UploadState.OPEN:
                raise FailedPrecondition("layer", f"the upload is {self.state.value}")
            buffer = self.buffers[column]
            if byte_offset != len(buffer):
                raise InvalidArgument(
                    f"{column}.byte_offset", f"chunk at {byte_offset}, expected {len(buffer)} (in order)"
                )
            end = byte_offset + len(data)
            if end > self.expected[column]:
                raise InvalidArgument(
                    column,
                    f"{end} bytes exceed the declared {self.expected[column]} ({self.point_count} points)",
                )
            self.budget.take(len(data))
            buffer += data

    def missing(self) -> list[str]:
        """Columns that have not received every byte, as 'name: got/expected'."""
        return [
            f"{name}: {len(self.buffers[name])}/{size} bytes"
            for name, size in self.expected.items()
            if len(self.buffers[name]) != size
        ]

    def to_points(self) -> LayerPoints:
        """The validated points (raises InvalidArgument naming the field)."""
        arrays: dict[str, NDArrayAny] = {}
        for name, (dtype, width) in column_specs(self.descriptor_dim).items():
            flat = np.frombuffer(self.buffers[name], dtype=dtype.newbyteorder("<"))
            shape = (self.point_count,) if name == "confidence" else (self.point_count, width)
            arrays[name] = flat.reshape(shape)
        return LayerPoints.from_columns(arrays)

    def release(self) -> None:
        """Drop the buffers and return their bytes to the budget (arrays made from them stay valid)."""
        with self._lock:
            held = sum(len(b) for b in self.buffers.values())
            self.buffers = {name: bytearray() for name in self.buffers}
            self.budget.give(held)
