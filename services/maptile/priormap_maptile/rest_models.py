"""Bodies and query parameters of the map-tile service's REST transport (as its OpenAPI document shows)."""

from __future__ import annotations

from pydantic import BaseModel, Field

from priormap.changes import (
    CHANGE_CELL_M,
    KIND_NAMES,
    ConfirmedChange,
    TileChange,
    TraversalChanges,
    kind_names,
)
from priormap.mapformat import LayerRecord, TraversalManifest
from priormap.retrieval import KNOWN_PATCH_COLUMNS, PATCH_COLUMNS
from priormap_maptile.catalog import TileDetail


class TileOut(BaseModel):
    """A tile key."""

    city: str
    tx: int
    ty: int


class TraversalOut(BaseModel):
    """A catalog entry."""

    traversal_id: str
    log_id: str
    city: str
    start_time_ns: int
    end_time_ns: int
    status: str
    point_count: int
    layer_count: int
    tiles: list[TileOut]
    feature_backend: str
    reconstruction_backend: str
    builder_version: str
    pca_basis_version: str
    committed_time_ns: int
    version: str

    @classmethod
    def of(cls, m: TraversalManifest) -> TraversalOut:
        """The entry of one manifest."""
        return cls(
            traversal_id=m.meta.traversal_id,
            log_id=m.meta.log_id,
            city=m.meta.city,
            start_time_ns=m.meta.start_time_ns,
            end_time_ns=m.meta.end_time_ns,
            status=m.status,
            point_count=m.point_count,
            layer_count=len(m.layers),
            tiles=[TileOut(city=t.city, tx=t.tx, ty=t.ty) for t in m.tiles],
            feature_backend=m.meta.feature_backend,
            reconstruction_backend=m.meta.reconstruction_backend,
            builder_version=m.meta.builder_version,
            pca_basis_version=m.meta.pca_basis_version,
            committed_time_ns=m.committed_time_ns,
            version=m.version,
        )


class TileLayerOut(BaseModel):
    """One traversal's layer of a tile."""

    layer_id: str
    traversal_id: str
    log_id: str
    start_time_ns: int
    end_time_ns: int
    point_count: int

    @classmethod
    def of(cls, r: LayerRecord) -> TileLayerOut:
        """The entry of one layer record."""
        return cls(
            layer_id=r.layer_id,
            traversal_id=r.traversal_id,
            log_id=r.log_id,
            start_time_ns=r.start_time_ns,
            end_time_ns=r.end_time_ns,
            point_count=r.point_count,
        )


class MergedLayerOut(BaseModel):
    """A tile's merged layer (tile compaction): voxels over the traversals it covers."""

    layer_id: str
    covered_traversal_ids: list[str]
    point_count: int
    voxel_m: float


class TileDetailOut(BaseModel):
    """One tile: its traversals, how fresh it is, and its merged layer."""

    city: str
    tx: int
    ty: int
    version: str
    traversal_count: int
    point_count: int
    last_seen_ns: int = Field(description="end time of the latest traversal over the tile")
    layers: list[TileLayerOut]
    merged: MergedLayerOut | None

    @classmethod
    def of(cls, detail: TileDetail) -> TileDetailOut:
        """The body of one tile."""
        m = detail.merged
        return cls(
            city=detail.key.city,
            tx=detail.key.tx,
            ty=detail.key.ty,
            version=detail.version,
            traversal_count=len({r.traversal_id for r in detail.layers}),
            point_count=sum(r.point_count for r in detail.layers),
            last_seen_ns=max(r.end_time_ns for r in detail.layers),
            layers=[TileLayerOut.of(r) for r in detail.layers],
            merged=None
            if m is None
            else MergedLayerOut(
                layer_id=m.layer.layer_id,
                covered_traversal_ids=list(m.layer.covers),
                point_count=m.layer.point_count,
                voxel_m=m.voxel_m,
            ),
        )


class DeletedOut(BaseModel):
    """A removed traversal and the tiles it leaves changed."""

    deleted: str
    tiles: list[TileOut]


class CoverageOut(BaseModel):
    """Traversals covering a tile, and its latest change."""

    city: str
    tx: int
    ty: int
    traversal_count: int
    point_count: int
    version: str
    change_score: float = Field(0.0, description="changed share of the tile at its latest change (0: none)")
    last_changed_ns: int = Field(0, description="when its latest change was observed (0: none)")


class ChangeOut(BaseModel):
    """What one traversal found changed in one tile (`priormap.changes`)."""

    city: str
    tx: int
    ty: int
    traversal_id: str = Field(description="the traversal that found the change")
    observed_time_ns: int = Field(description="when: the traversal's start")
    score: float = Field(description="changed share of the area both the prior and the traversal saw")
    changed_area_m2: float
    area_m2: dict[str, float] = Field(description="changed area per kind: removed, added, appearance")
    kinds: list[str] = Field(description="the kinds found in the tile")
    contradicted_voxels: int = Field(
        description="prior voxels seen through or repainted (their older points are dropped)"
    )
    bbox_m: list[float] | None = Field(
        description="[x_min, y_min, x_max, y_max] of the changed cells, city frame (null: no cell)"
    )
    cell_size_m: float = CHANGE_CELL_M
    cell_count: int
    cells_m: list[list[float]] = Field(
        description="the changed cells' lower corners [x_m, y_m], at most `max_cells` of them"
    )
    cell_kinds: list[list[str]] = Field(description="the kinds of each listed cell")
    truncated: bool = Field(description="whether cells were left out of `cells_m`")
    confirmed_time_ns: int | None = Field(
        default=None, description="with `confirmed`: since when a later traversal confirms these cells"
    )
    confirmed_by: str | None = Field(default=None, description="with `confirmed`: the traversal that did")

    @classmethod
    def confirmed(cls, found: ConfirmedChange, max_cells: int) -> ChangeOut:
        """The item of one change's confirmed part."""
        item = cls.of(found.doc, found.change, max_cells)
        item.confirmed_time_ns = found.confirmation.time_ns
        item.confirmed_by = found.confirmation.traversal_id
        return item

    @classmethod
    def of(cls, doc: TraversalChanges, change: TileChange, max_cells: int) -> ChangeOut:
        """The item of one tile change, listing at most `max_cells` cells."""
        corners = change.cells.astype(float) * CHANGE_CELL_M
        bbox = None
        if len(corners):
            lo, hi = corners.min(axis=0), corners.max(axis=0) + CHANGE_CELL_M
            bbox = [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])]
        listed = corners[:max_cells]
        return cls(
            city=change.tile.city,
            tx=change.tile.tx,
            ty=change.tile.ty,
            traversal_id=doc.traversal_id,
            observed_time_ns=doc.observed_time_ns,
            score=change.score,
            changed_area_m2=change.changed_area_m2,
            area_m2={name: change.area_of(bit) for bit, name in KIND_NAMES.items()},
            kinds=kind_names(change.kind_mask),
            contradicted_voxels=len(change.contradicted_voxels),
            bbox_m=bbox,
            cell_count=len(corners),
            cells_m=listed.tolist(),
            cell_kinds=[kind_names(int(k)) for k in change.kinds[:max_cells]],
            truncated=len(corners) > max_cells,
        )


class HealthOut(BaseModel):
    """Liveness."""

    status: str


class StatusOut(BaseModel):
    """What the service holds and does now."""

    status: str
    traversals: int
    layers: int
    cities: list[str]
    descriptor_dim: int
    uploads_in_progress: int
    upload_buffer_bytes: int


class PatchParams(BaseModel):
    """The query of `GET /v1/patch`: the ego pose `city_T_ego` (AV2 convention) and what to leave out."""

    city: str = Field(description="city code, e.g. `PIT` (upper case)")
    tx_m: float = Field(description="ego x in the city frame, metres")
    ty_m: float = Field(description="ego y in the city frame, metres")
    range_m: float = Field(description="half width of the square around the ego, metres (> 0)")
    tz_m: float = Field(0.0, description="ego z in the city frame, metres")
    qw: float = Field(1.0, description="rotation city_T_ego as a unit quaternion: w")
    qx: float = Field(0.0, description="rotation quaternion: x")
    qy: float = Field(0.0, description="rotation quaternion: y")
    qz: float = Field(0.0, description="rotation quaternion: z")
    query_time_ns: int = Field(0, description="time of the query; 0 turns the time-window exclusion off")
    current_log_id: str = Field("", description="log of the querying drive, left out of the prior")
    exclude_window_s: float | None = Field(
        None,
        description="traversals within this many seconds of `query_time_ns` are left out "
        "(default: the service's setting)",
    )
    exclude: list[str] | None = Field(None, description="traversal ids left out (repeat the parameter)")
    layer_policy: str = Field("all", description="`all` layers of each tile, or the `largest_k`")
    k: int = Field(0, description="layers per tile under `largest_k`")
    merge_voxel_m: float = Field(0.0, description="voxel edge of a merge of the layers, metres; 0 for none")
    columns: str = Field(
        ",".join(PATCH_COLUMNS),
        description=f"comma-separated output columns, from {', '.join(KNOWN_PATCH_COLUMNS)}",
    )
    keep_contradicted: bool = Field(
        False, description="keep the points a later traversal contradicted (left out by default)"
    )
