"""The zarr v3 store of the prior map: immutable layers plus one commit manifest per traversal.

Layout (keys relative to the store root; every node is a standard zarr v3 group or array)::

    zarr.json                               root group; attributes: format, tile size, descriptor D
    layers/<layer_id>/zarr.json             group; attributes: the layer's tile, traversal, counts
    layers/<layer_id>/<column>/zarr.json    one array per column (xyz_city, confidence, rgb, descriptor),
    layers/<layer_id>/<column>/c/...        a single uncompressed chunk each
    catalog/<traversal_id>/zarr.json        group; attributes: the traversal's commit manifest
    compactions/<city>_<tx>_<ty>/zarr.json  group; attributes: the tile's compaction manifest
    changes/<traversal_id>.json             the map changes a traversal found (`priormap.changes`),
                                            with the version of the manifest they were committed with

Commit protocol. A writer first writes its layers under fresh ids; they are invisible because no
manifest names them. Writing `catalog/<traversal_id>/zarr.json` (one object put, atomic on a local
directory through rename and on S3 by the protocol) is the commit: it makes all layers of the
traversal visible at once, and replacing it swaps a re-ingested traversal's layers atomically.
Writers of different traversals never write the same key, so concurrent writers need no lock;
replaced or abandoned layers are unreferenced and removed by `garbage_collect` after a grace period
(counted, for a replaced layer, from the `retired_time_ns` its group records, so a read that chose
it just before the commit still finds its data).
A traversal's changes document is written before its manifest and names the manifest's version:
a crash between the two leaves a document that no manifest names (a new traversal) or whose version
is not the manifest's (a re-ingest), and the catalog ignores both.
Compaction follows the same protocol: it writes a tile's merged layer under a fresh id (a layer group
with the merged columns, see `priormap.mapformat`), then puts `compactions/<tile>/zarr.json`, which names
it and the traversal layers it covers; that put is the commit, and it replaces the tile's previous
merged layer, which is retired and collected like a replaced traversal layer.

Reads of uncompressed single-chunk arrays bypass zarr's codec pipeline (measured several times slower
than the raw read) and read the chunk object directly; other encodings go through zarr.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import zarr
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import FsspecStore, LocalStore

from priormap.changes import TraversalChanges
from priormap.errors import FailedPrecondition, InvalidArgument, NotFound
from priormap.mapformat import (
    DEFAULT_DESCRIPTOR_DIM,
    FORMAT_VERSION,
    MERGED_COLUMNS,
    STORED_COLUMNS,
    TILE_SIZE_M,
    VOXEL_SIZE_M,
    CompactionManifest,
    LayerPoints,
    TileKey,
    TraversalManifest,
    column_shape,
    merged_column_specs,
    validate_id,
)
from priormap.typing import NDArrayAny


@dataclass(frozen=True)
class S3Options:
    """Connection settings of an S3-compatible object store."""

    endpoint_url: str = ""
    access_key: str = ""
    secret_key: str = ""
    region: str = ""


class StoreCorrupt(FailedPrecondition):
    """Data in the store does not match its metadata."""


class MapStore:
    """Reads and writes the map layout above on a local directory or an S3 prefix.

    Thread-safe: it holds no mutable state besides the zarr store handle.
    """

    def __init__(
        self,
        url: str,
        *,
        s3: S3Options | None = None,
        create: bool = True,
        descriptor_dim: int = DEFAULT_DESCRIPTOR_DIM,
    ) -> None:
        self.url = url
        self._local_root: Path | None = None
        if url.startswith("s3://"):
            # Listings must reflect other writers at once: no s3fs listing cache.
            options: dict[str, Any] = {"asynchronous": True, "use_listings_cache": False}
            s3 = s3 or S3Options()
            if s3.endpoint_url:
                options["endpoint_url"] = s3.endpoint_url
            if s3.access_key:
                options["key"] = s3.access_key
                options["secret"] = s3.secret_key
            if s3.region:
                options["client_kwargs"] = {"region_name": s3.region}
            self._store: LocalStore | FsspecStore = FsspecStore.from_url(url, storage_options=options)
        else:
            path = Path(url.removeprefix("file://")).expanduser().resolve()
            if create:
                path.mkdir(parents=True, exist_ok=True)
            elif not path.is_dir():
                raise NotFound("store", f"no map store at {url}")
            self._local_root = path
            self._store = LocalStore(path)
        self.info = self._open_root(create, descriptor_dim)

    # ------------------------------------------------------------------ root

    def _open_root(self, create: bool, descriptor_dim: int) -> dict[str, Any]:
        root = self._get_json("zarr.json")
        if root is None:
            if not create:
                raise NotFound("store", f"{self.url} is not a priormap store (no zarr.json)")
            attrs = {
                "format": FORMAT_VERSION,
                "tile_size_m": TILE_SIZE_M,
                "voxel_size_m": VOXEL_SIZE_M,
                "descriptor_dim": descriptor_dim,
                "created_time_ns": time.time_ns(),
            }
            self._put_group("", attrs)
            self._put_group("layers", {})
            self._put_group("catalog", {})
            return attrs
        attrs = dict(root.get("attributes", {}))
        if attrs.get("format") != FORMAT_VERSION:
            raise FailedPrecondition(
                "store", f"{self.url} has format {attrs.get('format')!r}, want {FORMAT_VERSION}"
            )
        return attrs

    @property
    def descriptor_dim(self) -> int:
        """D of every layer in this map."""
        return int(self.info["descriptor_dim"])

    # ------------------------------------------------------------- raw keys

    def _get_bytes(self, key: str) -> bytes | None:
        if self._local_root is not None:  # a key is a path under the root; a plain read costs microseconds
            try:
                return (self._local_root / key).read_bytes()
            except (FileNotFoundError, NotADirectoryError):
                return None
        buf = sync(self._store.get(key, prototype=default_buffer_prototype()))
        return None if buf is None else buf.to_bytes()

    def _get_json(self, key: str) -> dict[str, Any] | None:
        raw = self._get_bytes(key)
        if raw is None:
            return None
        try:
            data = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise StoreCorrupt(key, f"invalid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise StoreCorrupt(key, "expected a JSON object")
        return data

    def _put_group(self, path: str, attributes: Mapping[str, Any]) -> None:
        body = {"zarr_format": 3, "node_type": "group", "attributes": dict(attributes)}
        key = f"{path}/zarr.json" if path else "zarr.json"
        payload = json.dumps(body, separators=(",", ":"), sort_keys=True).encode()
        sync(self._store.set(key, default_buffer_prototype().buffer.from_bytes(payload)))

    def _delete_prefix(self, prefix: str) -> None:
        sync(self._store.delete_dir(prefix))
        if self._local_root is not None:  # LocalStore leaves empty directories behind
            path = self._local_root / prefix
            for dirpath, _dirs, _files in sorted(os.walk(path, topdown=False), reverse=True):
                with contextlib.suppress(OSError):  # not empty: another writer's data
                    os.rmdir(dirpath)

    def _list_dir(self, prefix: str) -> list[str]:
        async def collect() -> list[str]:
            return [name async for name in self._store.list_dir(prefix)]

        return sorted(n.rstrip("/") for n in sync(collect()))

    # ---------------------------------------------------------------- layers

    def new_layer_id(self) -> str:
        """A fresh, never reused layer id."""
        return uuid.uuid4().hex

    def write_layer(self, layer_id: str, tile: TileKey, traversal_id: str, points: LayerPoints) -> None:
        """Write one layer's arrays (not yet visible: only a manifest makes it so).

        Args:
            layer_id: from `new_layer_id`.
            tile: the tile all points lie in.
            traversal_id: owner, recorded for garbage collection and inspection.
            points: validated points in stored order (`LayerPoints.in_stored_order`).
        """
        if points.descriptor_dim != self.descriptor_dim:
            raise InvalidArgument(
                "descriptor", f"width {points.descriptor_dim} differs from the map's D={self.descriptor_dim}"
            )
        prefix = f"layers/{layer_id}"
        self._put_group(
            prefix,
            {
                "traversal_id": traversal_id,
                "city": tile.city,
                "tx": tile.tx,
                "ty": tile.ty,
                "point_count": points.point_count,
                "created_time_ns": time.time_ns(),
                "sorted_by": "x",
            },
        )
        self._write_arrays(prefix, points.columns())

    def write_merged_layer(
        self, layer_id: str, tile: TileKey, columns: Mapping[str, NDArrayAny], traversal_count: int
    ) -> None:
        """Write a merged layer's arrays (not yet visible: only a compaction manifest makes it so).

        Args:
            layer_id: from `new_layer_id`.
            tile: the tile all points lie in.
            columns: every column of `MERGED_COLUMNS` in stored order, with the map's D.
            traversal_count: traversals it covers (recorded for inspection).
        """
        specs = merged_column_specs(self.descriptor_dim)
        n = int(columns["xyz_city"].shape[0])
        for name in MERGED_COLUMNS:
            dtype, width = specs[name]
            if name not in columns:
                raise InvalidArgument(name, "column of a merged layer is missing")
            value = columns[name]
            if value.dtype != dtype or value.shape != column_shape(name, n, width):
                raise InvalidArgument(name, f"is {value.shape} {value.dtype}, expected {dtype} x {width}")
        prefix = f"layers/{layer_id}"
        self._put_group(
            prefix,
            {
                "kind": "merged",
                "traversal_id": "",
                "covers": traversal_count,
                "city": tile.city,
                "tx": tile.tx,
                "ty": tile.ty,
                "point_count": n,
                "created_time_ns": time.time_ns(),
                "sorted_by": "x",
            },
        )
        self._write_arrays(prefix, {name: columns[name] for name in MERGED_COLUMNS})

    def _write_arrays(self, prefix: str, columns: Mapping[str, NDArrayAny]) -> None:
        for name, values in columns.items():
            chunks = tuple(max(1, s) for s in values.shape)
            array = zarr.create_array(
                self._store,
                name=f"{prefix}/{name}",
                shape=values.shape,
                chunks=chunks,
                dtype=values.dtype,
                compressors=None,
                fill_value=0,
                config={"write_empty_chunks": True},
                overwrite=True,
            )
            array[...] = values

    def read_layer_columns(
        self, layer_id: str, point_count: int, columns: tuple[str, ...] = STORED_COLUMNS
    ) -> dict[str, NDArrayAny]:
        """Read stored columns of a layer; raises StoreCorrupt when sizes disagree with the catalog.

        Columns only a merged layer has (`MERGED_COLUMNS`) are read the same way.
        """
        specs = merged_column_specs(self.descriptor_dim)
        out: dict[str, NDArrayAny] = {}
        for name in columns:
            dtype, width = specs[name]
            out[name] = self._read_array(
                f"layers/{layer_id}/{name}", column_shape(name, point_count, width), dtype
            )
        return out

    def _read_array(self, key: str, shape: tuple[int, ...], dtype: np.dtype[Any]) -> NDArrayAny:
        meta = self._get_json(f"{key}/zarr.json")
        if meta is None:
            raise StoreCorrupt(key, "array is missing")
        if tuple(meta["shape"]) != shape or np.dtype(meta["data_type"]) != dtype:
            raise StoreCorrupt(
                key, f"array is {meta['shape']} {meta['data_type']}, catalog says {shape} {dtype}"
            )
        codecs = meta.get("codecs", [])
        chunk_shape = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
        raw_ok = (
            len(codecs) == 1
            and codecs[0].get("name") == "bytes"
            and codecs[0].get("configuration", {}).get("endian", "little") == "little"
            and chunk_shape == tuple(max(1, s) for s in shape)
            and meta.get("chunk_key_encoding", {}).get("name") == "default"
        )
        if not raw_ok:  # any other encoding: let zarr decode it
            return np.asarray(zarr.open_array(self._store, path=key, mode="r")[...])
        separator = meta["chunk_key_encoding"].get("configuration", {}).get("separator", "/")
        chunk_key = f"{key}/c" + separator + separator.join("0" for _ in shape)
        expected = int(np.prod(shape)) * dtype.itemsize
        if self._local_root is not None:
            path = self._local_root / chunk_key
            try:
                data = np.fromfile(path, dtype=dtype)
            except FileNotFoundError:
                data = np.zeros(int(np.prod(shape)), dtype=dtype)  # an unwritten chunk is the fill value
        else:
            raw = self._get_bytes(chunk_key)
            data = (
                np.zeros(int(np.prod(shape)), dtype=dtype) if raw is None else np.frombuffer(raw, dtype=dtype)
            )
        if data.nbytes != expected:
            raise StoreCorrupt(chunk_key, f"chunk holds {data.nbytes} bytes, expected {expected}")
        return data.reshape(shape)

    def delete_layer(self, layer_id: str) -> None:
        """Remove a layer's data (callers make sure no manifest names it)."""
        validate_id(layer_id, "layer_id")
        self._delete_prefix(f"layers/{layer_id}")

    def list_layer_ids(self) -> list[str]:
        """Every layer id with data in the store, committed or not.

        Ids come from the keys themselves, not from directory listings: object stores with a filer
        (SeaweedFS) keep empty directory entries after a delete.
        """

        async def collect() -> set[str]:
            ids = set()
            async for key in self._store.list_prefix("layers/"):
                parts = key.split("/")
                if len(parts) > 2:
                    ids.add(parts[1])
            return ids

        return sorted(sync(collect()))

    def mark_layer_retired(self, layer_id: str, time_ns: int) -> None:
        """Record when a commit or delete stopped naming the layer (garbage collection waits from then)."""
        attrs = self.layer_attributes(layer_id)
        if attrs is not None:
            self._put_group(f"layers/{layer_id}", dict(attrs, retired_time_ns=time_ns))

    def layer_attributes(self, layer_id: str) -> dict[str, Any] | None:
        """The layer group's attributes, or None when its metadata was never written."""
        meta = self._get_json(f"layers/{layer_id}/zarr.json")
        return None if meta is None else dict(meta.get("attributes", {}))

    # -------------------------------------------------------------- catalog

    def put_manifest(self, manifest: TraversalManifest) -> None:
        """Commit: one atomic object put that makes (or replaces) the traversal's layers visible."""
        self._put_group(f"catalog/{manifest.meta.traversal_id}", manifest.to_json())

    def delete_manifest(self, traversal_id: str) -> None:
        """Un-commit a traversal: its layers leave retrieval at once (data removed by GC)."""
        validate_id(traversal_id, "traversal_id")
        self._delete_prefix(f"catalog/{traversal_id}")

    def read_manifest(self, traversal_id: str) -> TraversalManifest | None:
        """The traversal's manifest, or None."""
        meta = self._get_json(f"catalog/{traversal_id}/zarr.json")
        if meta is None:
            return None
        return TraversalManifest.from_json(meta.get("attributes", {}))

    def manifest_stamps(self) -> dict[str, str]:
        """Traversal id -> a stamp of its committed manifest, from one listing (no manifest is read).

        The stamp changes whenever the manifest object is replaced: its size and modification time in
        a local store, its ETag on S3. A catalog re-reads only the manifests whose stamp moved.
        """
        if self._local_root is not None:
            stamps = {}
            for entry in os.scandir(self._local_root / "catalog"):
                try:
                    stat = os.stat(os.path.join(entry.path, "zarr.json"))
                except (FileNotFoundError, NotADirectoryError):  # the group itself, or deleted meanwhile
                    continue
                stamps[entry.name] = f"{stat.st_mtime_ns}:{stat.st_size}"
            return stamps
        store = cast(FsspecStore, self._store)
        root = f"{store.path.rstrip('/')}/catalog"
        found = sync(store.fs._find(root, detail=True))  # one paged LIST of the catalog's keys
        stamps = {}
        for key, info in found.items():
            parts = key[len(root) :].strip("/").split("/")
            if len(parts) == 2 and parts[1] == "zarr.json":
                stamps[parts[0]] = str(info.get("ETag") or info.get("etag") or info.get("LastModified"))
        return stamps

    def list_manifests(self) -> list[TraversalManifest]:
        """Every committed traversal."""
        manifests = []
        for name in self._list_dir("catalog"):
            if name == "zarr.json":
                continue
            manifest = self.read_manifest(name)
            if manifest is not None:
                manifests.append(manifest)
        return manifests

    # -------------------------------------------------------------- changes

    @staticmethod
    def _changes_key(traversal_id: str) -> str:
        return f"changes/{validate_id(traversal_id, 'traversal_id')}.json"

    def put_changes(self, changes: TraversalChanges, manifest_version: str) -> None:
        """Store a traversal's changes for the manifest of `manifest_version` (written next)."""
        body = dict(changes.to_json(), manifest_version=manifest_version, written_time_ns=time.time_ns())
        payload = json.dumps(body, separators=(",", ":"), sort_keys=True).encode()
        key = self._changes_key(changes.traversal_id)
        sync(self._store.set(key, default_buffer_prototype().buffer.from_bytes(payload)))

    def read_changes(self, traversal_id: str, manifest_version: str) -> TraversalChanges | None:
        """The traversal's changes if they were committed with this manifest version, else None.

        Raises:
            StoreCorrupt: the document is not a valid changes document.
        """
        key = self._changes_key(traversal_id)
        data = self._get_json(key)
        if data is None or data.get("manifest_version") != manifest_version:
            return None  # none, or an orphan of a commit that never wrote its manifest
        try:
            changes = TraversalChanges.from_json(data)
        except InvalidArgument as exc:
            raise StoreCorrupt(key, exc.message) from exc
        if changes.traversal_id != traversal_id:
            raise StoreCorrupt(key, f"names traversal {changes.traversal_id!r}")
        return changes

    def changes_written_ns(self, traversal_id: str) -> int | None:
        """When the traversal's changes document was written, or None when there is none."""
        data = self._get_json(self._changes_key(traversal_id))
        return None if data is None else int(data.get("written_time_ns", 0))

    def delete_changes(self, traversal_id: str) -> None:
        """Remove a traversal's changes document (if any)."""
        sync(self._store.delete(self._changes_key(traversal_id)))

    def list_changes(self) -> list[str]:
        """Traversal ids with a changes document, committed or orphaned."""

        async def collect() -> list[str]:
            return [key async for key in self._store.list_prefix("changes/")]

        found = (k.removeprefix("changes/") for k in sync(collect()))
        return sorted(k.removesuffix(".json") for k in found if k.endswith(".json") and "/" not in k)

    # ----------------------------------------------------------- compaction

    @staticmethod
    def _compaction_key(tile: TileKey) -> str:
        return f"compactions/{tile.city}_{tile.tx}_{tile.ty}"

    def put_compaction(self, manifest: CompactionManifest) -> None:
        """Commit a tile's merged layer: one atomic object put that makes (or replaces) it visible."""
        if self._get_json("compactions/zarr.json") is None:  # stores made before compaction lack the group
            self._put_group("compactions", {})
        self._put_group(self._compaction_key(manifest.tile), manifest.to_json())

    def delete_compaction(self, tile: TileKey) -> None:
        """Withdraw a tile's merged layer (its data is removed by GC)."""
        self._delete_prefix(self._compaction_key(tile))

    def read_compaction(self, tile: TileKey) -> CompactionManifest | None:
        """The tile's compaction manifest, or None."""
        return self._compaction_at(self._compaction_key(tile))

    def _compaction_at(self, key: str) -> CompactionManifest | None:
        meta = self._get_json(f"{key}/zarr.json")
        if meta is None:
            return None
        try:
            return CompactionManifest.from_json(meta.get("attributes", {}))
        except InvalidArgument as exc:
            raise StoreCorrupt(key, exc.message) from exc

    def list_compactions(self) -> list[CompactionManifest]:
        """Every tile's compaction manifest."""
        manifests = []
        for name in self._list_dir("compactions"):
            if name == "zarr.json":
                continue
            manifest = self._compaction_at(f"compactions/{name}")
            if manifest is not None:
                manifests.append(manifest)
        return manifests

    def close(self) -> None:
        """Release the store handle."""
        self._store.close()
