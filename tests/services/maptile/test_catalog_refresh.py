"""A replica's catalog refresh reads only the manifests that changed (one listing, then the new or
replaced ones), on a local store and on real S3 (SeaweedFS), and still sees every commit and delete."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from priormap.geometry import SE3
from priormap_maptile.service import MapTileService
from priormap_maptile.store import MapStore, S3Options
from priormap_maptile.synthetic import synthetic_traversal
from tests.services.maptile.conftest import ingest
from tests.support.seaweed import seaweed_s3


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Options]:
    with seaweed_s3(tmp_path_factory.mktemp("seaweed-refresh")) as info:
        yield S3Options(
            endpoint_url=info.endpoint_url, access_key=info.access_key, secret_key=info.secret_key
        )


def _open(where: str, tmp_path: Path, s3: S3Options | None) -> tuple[MapTileService, MapTileService]:
    url = str(tmp_path / "map.zarr") if where == "local" else f"s3://priormap/refresh/{tmp_path.name}"
    writer = MapTileService(MapStore(url, s3=s3, descriptor_dim=8))
    return writer, MapTileService(MapStore(url, s3=s3, create=False))


def _counting_reads(service: MapTileService) -> list[str]:
    reads: list[str] = []
    real = service.store.read_manifest

    def read(traversal_id: str):  # type: ignore[no-untyped-def]
        reads.append(traversal_id)
        return real(traversal_id)

    service.store.read_manifest = read  # type: ignore[method-assign]
    return reads


@pytest.mark.parametrize("where", ["local", "s3"])
def test_a_refresh_reads_only_what_changed(
    where: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    s3 = request.getfixturevalue("s3") if where == "s3" else None
    writer, replica = _open(where, tmp_path, s3)
    try:
        for i in range(3):
            ingest(writer, *synthetic_traversal(i, city="PIT", points_per_tile=200, descriptor_dim=8))
        reads = _counting_reads(replica)
        replica.refresh()
        assert sorted(reads) == ["trav-0000", "trav-0001", "trav-0002"]
        reads.clear()
        assert replica.refresh() == [] and reads == []  # nothing changed: one listing, no read
        ingest(writer, *synthetic_traversal(1, city="PIT", points_per_tile=300, descriptor_dim=8, seed=9))
        writer.delete_traversal("trav-0002")
        changed = replica.refresh()
        assert reads == ["trav-0001"] and changed  # the re-ingest read once; the delete needs no read
        assert [m.meta.traversal_id for m in replica.list_traversals()] == ["trav-0000", "trav-0001"]
        query = dict(city="PIT", city_T_ego=SE3.identity(), range_m=200.0)
        mine, theirs = (
            writer.get_patch(writer.make_query(**query)),
            replica.get_patch(replica.make_query(**query)),
        )
        assert theirs.point_count == mine.point_count > 0
        np.testing.assert_array_equal(theirs.columns["xyz_ego"], mine.columns["xyz_ego"])
    finally:
        writer.close()
        replica.close()
