"""Codecs between the core types and the protobuf wire contract (`proto/priormap/v1`).

Messages, queries, patches, layer writes and the tile fetch; the column streams and the encoded frames
of the bulk streams (patches, tiles) are in `priormap.frames`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from typing import cast

import numpy as np
from google.protobuf.message import DecodeError

from priormap.errors import FailedPrecondition, InvalidArgument
from priormap.frames import (
    CHUNK_BYTES,
    PATCH_DATA_FIELD,
    TILES_DATA_FIELD,
    ChunkLike,
    ColumnAssembler,
    M,
    column_spec,
    decode_data_frame,
    iter_column_chunks,
    iter_column_frames,
    parse_frame,
)
from priormap.geometry import SE3, PinholeIntrinsics
from priormap.mapformat import (
    FLAT_COLUMNS,
    LayerPoints,
    LayerRecord,
    TileKey,
    TraversalManifest,
    TraversalMeta,
    validate_label,
)
from priormap.retrieval import LayerPolicy, Patch, PatchLayer, PatchPlan, PatchQuery, ScratchColumns
from priormap.typing import NDArrayAny
from priormap.v1 import common_pb2, maptile_pb2, perception_pb2

_POLICY_TO_PROTO = {"all": maptile_pb2.LAYER_POLICY_ALL, "largest_k": maptile_pb2.LAYER_POLICY_LARGEST_K}
_POLICY_FROM_PROTO = {v: k for k, v in _POLICY_TO_PROTO.items()}


# ------------------------------------------------------------------ small types


def parse_message(message_type: type[M], data: bytes, field: str = "request") -> M:
    """Decode protobuf bytes that arrived outside gRPC (Zenoh); undecodable bytes are InvalidArgument."""
    message = message_type()
    try:
        message.ParseFromString(data)
    except DecodeError as exc:
        raise InvalidArgument(field, f"not a valid {message_type.__name__} message ({exc})") from exc
    return message


def se3_to_proto(pose: SE3) -> common_pb2.SE3:
    """Pose message."""
    return common_pb2.SE3(
        rotation_row_major=[float(v) for v in pose.rotation.reshape(-1)],
        translation_m=[float(v) for v in pose.translation],
    )


def se3_from_proto(message: common_pb2.SE3, field: str) -> SE3:
    """Validated pose; errors name `field`."""
    if len(message.rotation_row_major) != 9:
        raise InvalidArgument(
            f"{field}.rotation_row_major", f"expected 9 values, got {len(message.rotation_row_major)}"
        )
    if len(message.translation_m) != 3:
        raise InvalidArgument(
            f"{field}.translation_m", f"expected 3 values, got {len(message.translation_m)}"
        )
    rotation = np.array(message.rotation_row_major, dtype=np.float64).reshape(3, 3)
    return SE3(rotation, np.array(message.translation_m, dtype=np.float64), field)


def intrinsics_to_proto(intrinsics: PinholeIntrinsics) -> perception_pb2.PinholeIntrinsics:
    """Camera intrinsics message."""
    return perception_pb2.PinholeIntrinsics(
        fx_px=intrinsics.fx_px,
        fy_px=intrinsics.fy_px,
        cx_px=intrinsics.cx_px,
        cy_px=intrinsics.cy_px,
        width_px=intrinsics.width_px,
        height_px=intrinsics.height_px,
    )


def intrinsics_from_proto(message: perception_pb2.PinholeIntrinsics, field: str) -> PinholeIntrinsics:
    """Validated camera intrinsics; errors name `field`."""
    try:
        return PinholeIntrinsics(
            fx_px=message.fx_px,
            fy_px=message.fy_px,
            cx_px=message.cx_px,
            cy_px=message.cy_px,
            width_px=message.width_px,
            height_px=message.height_px,
        )
    except InvalidArgument as exc:
        raise InvalidArgument(f"{field}.{exc.field}", exc.message) from exc


def tile_to_proto(key: TileKey) -> common_pb2.TileKey:
    """Tile key message."""
    return common_pb2.TileKey(city=key.city, tx=key.tx, ty=key.ty)


def tile_from_proto(message: common_pb2.TileKey) -> TileKey:
    """Tile key."""
    return TileKey(message.city, int(message.tx), int(message.ty))


def meta_to_proto(meta: TraversalMeta) -> maptile_pb2.TraversalMeta:
    """Traversal metadata message."""
    return maptile_pb2.TraversalMeta(
        traversal_id=meta.traversal_id,
        log_id=meta.log_id,
        city=meta.city,
        start_time_ns=meta.start_time_ns,
        end_time_ns=meta.end_time_ns,
        builder_version=meta.builder_version,
        feature_backend=meta.feature_backend,
        pca_basis_version=meta.pca_basis_version,
        descriptor_dim=meta.descriptor_dim,
        reconstruction_backend=meta.reconstruction_backend,
    )


def meta_from_proto(message: maptile_pb2.TraversalMeta) -> TraversalMeta:
    """Validated traversal metadata (errors name the `meta.` field)."""
    try:
        return TraversalMeta(
            traversal_id=message.traversal_id,
            log_id=message.log_id,
            city=message.city,
            start_time_ns=int(message.start_time_ns),
            end_time_ns=int(message.end_time_ns),
            builder_version=validate_label(message.builder_version, "builder_version"),
            feature_backend=validate_label(message.feature_backend, "feature_backend") or "none",
            pca_basis_version=validate_label(message.pca_basis_version, "pca_basis_version"),
            descriptor_dim=int(message.descriptor_dim),
            reconstruction_backend=validate_label(message.reconstruction_backend, "reconstruction_backend"),
        )
    except InvalidArgument as exc:
        raise InvalidArgument(f"meta.{exc.field}", exc.message) from exc


def manifest_to_proto(manifest: TraversalManifest) -> maptile_pb2.TraversalInfo:
    """Catalog entry message."""
    return maptile_pb2.TraversalInfo(
        meta=meta_to_proto(manifest.meta),
        status=manifest.status,
        tiles=[tile_to_proto(t) for t in manifest.tiles],
        point_count=manifest.point_count,
        committed_time_ns=manifest.committed_time_ns,
        version=manifest.version,
    )


def layer_info_to_proto(layer: LayerRecord) -> maptile_pb2.LayerInfo:
    """Layer description message."""
    return maptile_pb2.LayerInfo(
        layer_id=layer.layer_id,
        traversal_id=layer.traversal_id,
        log_id=layer.log_id,
        tile=tile_to_proto(layer.tile),
        point_count=layer.point_count,
        start_time_ns=layer.start_time_ns,
        end_time_ns=layer.end_time_ns,
        covered_traversal_ids=list(layer.covers),
    )


def layer_info_from_proto(
    message: maptile_pb2.LayerInfo, bbox: tuple[float, float, float, float], descriptor_dim: int
) -> LayerRecord:
    """Layer record on the client side (bbox recomputed from the received points)."""
    return LayerRecord(
        layer_id=message.layer_id,
        traversal_id=message.traversal_id,
        log_id=message.log_id,
        tile=tile_from_proto(message.tile),
        point_count=int(message.point_count),
        start_time_ns=int(message.start_time_ns),
        end_time_ns=int(message.end_time_ns),
        bbox=bbox,
        descriptor_dim=descriptor_dim,
        covers=tuple(message.covered_traversal_ids),
    )


# --------------------------------------------------------------------- queries


def query_to_proto(query: PatchQuery) -> maptile_pb2.PatchRequest:
    """Patch request message."""
    return maptile_pb2.PatchRequest(
        city=query.city,
        city_T_ego=se3_to_proto(query.city_T_ego),
        range_m=query.range_m,
        query_time_ns=query.query_time_ns,
        current_log_id=query.current_log_id,
        exclude_window_s=query.exclude_window_s,
        exclude_traversal_ids=sorted(query.exclude_traversal_ids),
        layer_policy=_POLICY_TO_PROTO[query.layer_policy],
        k=query.k,
        merge_voxel_m=query.merge_voxel_m,
        columns=list(query.columns),
        keep_contradicted=query.keep_contradicted,
    )


def query_from_proto(
    message: maptile_pb2.PatchRequest, *, default_window_s: float, max_range_m: float
) -> PatchQuery:
    """Validated query (errors name the request field)."""
    if message.layer_policy not in _POLICY_FROM_PROTO:
        raise InvalidArgument("layer_policy", f"unknown value {message.layer_policy}")
    return PatchQuery(
        city=message.city,
        city_T_ego=se3_from_proto(message.city_T_ego, "city_T_ego"),
        range_m=float(message.range_m),
        query_time_ns=int(message.query_time_ns),
        current_log_id=message.current_log_id,
        exclude_window_s=float(message.exclude_window_s)
        if message.HasField("exclude_window_s")
        else default_window_s,
        exclude_traversal_ids=frozenset(message.exclude_traversal_ids),
        layer_policy=cast(LayerPolicy, _POLICY_FROM_PROTO[message.layer_policy]),
        k=int(message.k),
        merge_voxel_m=float(message.merge_voxel_m),
        columns=tuple(message.columns) if message.columns else ("xyz_ego", "confidence", "rgb", "descriptor"),
        keep_contradicted=bool(message.keep_contradicted),
        max_range_m=max_range_m,
    )


# ----------------------------------------------------------------------- patches


def _patch_header(
    point_count: int,
    columns: Sequence[common_pb2.ColumnSpec],
    layers: Sequence[PatchLayer],
    merged: bool,
    excluded: Sequence[str],
    tiles_considered: int,
) -> maptile_pb2.PatchHeader:
    return maptile_pb2.PatchHeader(
        point_count=point_count,
        columns=list(columns),
        layers=[
            maptile_pb2.PatchLayer(
                layer_id=pl.layer.layer_id,
                traversal_id=pl.layer.traversal_id,
                log_id=pl.layer.log_id,
                tile=tile_to_proto(pl.layer.tile),
                point_count=pl.point_count,
                row_offset=pl.row_offset,
                covered_traversal_ids=list(pl.layer.covers),
            )
            for pl in layers
        ],
        merged=merged,
        excluded_traversal_ids=list(excluded),
        tiles_considered=tiles_considered,
    )


def plan_header(plan: PatchPlan) -> maptile_pb2.PatchHeader:
    """The header of a planned patch: its columns, points and layers (before any row is copied)."""
    specs = []
    for name, (dtype, tail) in plan.column_shapes().items():
        width = int(math.prod(tail)) if tail else 1
        specs.append(common_pb2.ColumnSpec(name=name, dtype=np.dtype(dtype).name, width=width))
    return _patch_header(
        plan.point_count, specs, plan.layers(), False, plan.excluded_traversal_ids, plan.tiles_considered
    )


def patch_header(patch: Patch) -> maptile_pb2.PatchHeader:
    """The header of an assembled patch (e.g. merged)."""
    return _patch_header(
        patch.point_count,
        [column_spec(n, a) for n, a in patch.columns.items()],
        patch.layers,
        patch.merged,
        patch.excluded_traversal_ids,
        patch.tiles_considered,
    )


def row_bytes(spec: common_pb2.ColumnSpec) -> int:
    """Bytes of one row of a declared column."""
    return np.dtype(spec.dtype).itemsize * (1 if spec.name in FLAT_COLUMNS else int(spec.width))


def plan_frames(plan: PatchPlan, chunk_bytes: int = CHUNK_BYTES) -> Iterator[bytes]:
    """A planned patch as encoded PatchChunk frames: the header, then each layer's rows as it is cropped.

    Layers are cropped one at a time while earlier ones are on the wire, so the sender never holds
    the whole patch; the receiver places each chunk at its byte offset.
    """
    header = plan_header(plan)
    sizes = {spec.name: row_bytes(spec) for spec in header.columns}
    yield maptile_pb2.PatchChunk(header=header).SerializeToString()
    scratch = ScratchColumns()  # each layer is cropped into the same buffers, then copied into its frames
    for placed, cols in plan.iter_layers(scratch):
        offsets = {name: placed.row_offset * sizes[name] for name in cols}
        yield from iter_column_frames(PATCH_DATA_FIELD, cols, offsets, chunk_bytes=chunk_bytes)


def patch_frames(patch: Patch, chunk_bytes: int = CHUNK_BYTES) -> Iterator[bytes]:
    """An assembled patch (e.g. merged) as encoded PatchChunk frames."""
    yield maptile_pb2.PatchChunk(header=patch_header(patch)).SerializeToString()
    yield from iter_column_frames(PATCH_DATA_FIELD, patch.columns, {}, chunk_bytes=chunk_bytes)


def patch_chunks(patch: Patch, chunk_bytes: int = CHUNK_BYTES) -> Iterator[maptile_pb2.PatchChunk]:
    """A patch as a stream of messages: header, then the column bytes."""
    header = maptile_pb2.PatchHeader(
        point_count=patch.point_count,
        columns=[column_spec(n, a) for n, a in patch.columns.items()],
        layers=[
            maptile_pb2.PatchLayer(
                layer_id=pl.layer.layer_id,
                traversal_id=pl.layer.traversal_id,
                log_id=pl.layer.log_id,
                tile=tile_to_proto(pl.layer.tile),
                point_count=pl.point_count,
                row_offset=pl.row_offset,
                covered_traversal_ids=list(pl.layer.covers),
            )
            for pl in patch.layers
        ],
        merged=patch.merged,
        excluded_traversal_ids=list(patch.excluded_traversal_ids),
        tiles_considered=patch.tiles_considered,
    )
    yield maptile_pb2.PatchChunk(header=header)
    for chunk in iter_column_chunks(patch.columns, chunk_bytes=chunk_bytes):
        yield maptile_pb2.PatchChunk(data=chunk)


def patch_from_chunks(chunks: Iterable[maptile_pb2.PatchChunk]) -> Patch:
    """Reassemble a streamed patch (client side)."""
    iterator = iter(chunks)
    first = next(iterator, None)
    if first is None or first.WhichOneof("part") != "header":
        raise FailedPrecondition("stream", "patch stream did not start with a header")
    header = first.header
    assembler = ColumnAssembler(header.columns, int(header.point_count), "patch")
    for chunk in iterator:
        if chunk.WhichOneof("part") != "data":
            raise FailedPrecondition("stream", "second header in a patch stream")
        assembler.add(chunk.data)
    return patch_from_header(header, assembler.finish())


def patch_from_frames(frames: Iterable[bytes | memoryview]) -> Patch:
    """Reassemble a patch from its serialized PatchChunk frames, each payload copied once, into place."""
    iterator = iter(frames)
    first = next(iterator, None)
    head = None if first is None else parse_frame(maptile_pb2.PatchChunk, first, "patch stream")
    if head is None or head.WhichOneof("part") != "header":
        raise FailedPrecondition("stream", "patch stream did not start with a header")
    assembler = ColumnAssembler(head.header.columns, int(head.header.point_count), "patch")
    for frame in iterator:
        assembler.add(_data_of_frame(maptile_pb2.PatchChunk, PATCH_DATA_FIELD, frame, "patch stream"))
    return patch_from_header(head.header, assembler.finish())


def _data_of_frame(
    message_type: type[maptile_pb2.PatchChunk] | type[maptile_pb2.TilesChunk],
    outer_field: int,
    frame: bytes | memoryview,
    stream: str,
) -> ChunkLike:
    """The column chunk a data frame carries (a view where it can be); a second header is refused."""
    chunk = decode_data_frame(frame, outer_field)
    if chunk is not None:
        return chunk
    message = parse_frame(message_type, frame, stream)
    if message.WhichOneof("part") != "data":
        raise FailedPrecondition("stream", f"second header in a {stream}")
    return message.data


def patch_from_header(header: maptile_pb2.PatchHeader, columns: dict[str, NDArrayAny]) -> Patch:
    """The patch a header describes, over its received columns."""
    layers = tuple(
        PatchLayer(
            LayerRecord(
                pl.layer_id,
                pl.traversal_id,
                pl.log_id,
                tile_from_proto(pl.tile),
                int(pl.point_count),
                0,
                0,
                (0.0, 0.0, 0.0, 0.0),
                0,
                tuple(pl.covered_traversal_ids),
            ),
            int(pl.row_offset),
            int(pl.point_count),
        )
        for pl in header.layers
    )
    return Patch(
        columns, layers, header.merged, tuple(header.excluded_traversal_ids), int(header.tiles_considered)
    )


def patch_to_blob(patch: Patch) -> bytes:
    """A whole patch as one self-describing message (Zenoh replies): the chunks, length-prefixed."""
    parts = []
    for chunk in patch_chunks(patch):
        payload = chunk.SerializeToString()
        parts.append(len(payload).to_bytes(8, "little"))
        parts.append(payload)
    return b"".join(parts)


def patch_from_blob(blob: bytes | memoryview) -> Patch:
    """Inverse of `patch_to_blob`."""
    view = memoryview(blob)

    def chunks() -> Iterator[maptile_pb2.PatchChunk]:
        offset = 0
        while offset < len(view):
            if offset + 8 > len(view):
                raise FailedPrecondition("blob", "truncated patch blob")
            size = int.from_bytes(view[offset : offset + 8], "little")
            offset += 8
            if offset + size > len(view):
                raise FailedPrecondition("blob", "truncated patch blob")
            message = maptile_pb2.PatchChunk()
            message.ParseFromString(bytes(view[offset : offset + size]))
            offset += size
            yield message

    return patch_from_chunks(chunks())


# ------------------------------------------------------------------- layer writes


def put_layer_chunks(
    session_id: str, tile: TileKey, points: LayerPoints, chunk_bytes: int = CHUNK_BYTES
) -> Iterator[maptile_pb2.PutLayerChunk]:
    """A layer as a PutLayer client stream."""
    cols = points.columns()
    header = maptile_pb2.LayerHeader(
        session_id=session_id,
        tile=tile_to_proto(tile),
        point_count=points.point_count,
        columns=[column_spec(n, a) for n, a in cols.items()],
    )
    yield maptile_pb2.PutLayerChunk(header=header)
    for chunk in iter_column_chunks(cols, chunk_bytes=chunk_bytes):
        yield maptile_pb2.PutLayerChunk(data=chunk)


# -------------------------------------------------------------------- tile fetch


def tile_records_from_header(header: maptile_pb2.TilesHeader) -> dict[str, maptile_pb2.LayerInfo]:
    """Layer id -> description, for every layer a tiles stream will carry."""
    return {layer.layer_id: layer for tile in header.tiles for layer in tile.layers}


def tile_chunks_of_frames(frames: Iterable[bytes | memoryview]) -> Iterator[ChunkLike]:
    """The column chunks of a tiles stream's serialized data frames (views where they can be)."""
    for frame in frames:
        yield _data_of_frame(maptile_pb2.TilesChunk, TILES_DATA_FIELD, frame, "tiles stream")


def layers_from_tile_stream(
    header: maptile_pb2.TilesHeader, chunks: Iterable[ChunkLike]
) -> dict[str, dict[str, NDArrayAny]]:
    """Reassemble the per-layer columns of a tiles stream."""
    infos = tile_records_from_header(header)
    assemblers = {
        lid: ColumnAssembler(header.columns, int(info.point_count), f"layer {lid}")
        for lid, info in infos.items()
    }
    for chunk in chunks:
        assembler = assemblers.get(chunk.layer_id)
        if assembler is None:
            raise InvalidArgument("data.layer_id", f"undeclared layer {chunk.layer_id!r}")
        assembler.add(chunk)
    return {lid: a.finish() for lid, a in assemblers.items()}


def bbox_of(xyz_city: NDArrayAny) -> tuple[float, float, float, float]:
    """Exact (x_min, y_min, x_max, y_max) of stored float32 points."""
    lo, hi = xyz_city[:, :2].min(axis=0), xyz_city[:, :2].max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])
