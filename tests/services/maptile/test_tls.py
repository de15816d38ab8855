"""The map-tile service with TLS on every transport: gRPC and Arrow Flight with mutual TLS, Zenoh over a
TLS link."""

from __future__ import annotations

import json
import time

import grpc
import numpy as np
import pytest
import zenoh

from priormap import keys, wire
from priormap.geometry import SE3
from priormap.retrieval import PatchQuery
from priormap.transport import ClientTls
from priormap_client import MapTileClient, ServiceUnavailable
from priormap_maptile.synthetic import synthetic_traversal
from tests.support.procs import maptile_process
from tests.support.tls import make_tls

QUERY = PatchQuery(city="PIT", city_T_ego=SE3.from_yaw(0.1, np.array([2.0, 2.0, 0.0])), range_m=30.0)


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory):
    root = tmp_path_factory.mktemp("tls-maptile")
    tls = make_tls(root / "certs")
    zenoh_file = root / "zenoh.json5"
    link = {"root_ca_certificate": str(tls.ca), "listen_certificate": str(tls.cert)}
    link["listen_private_key"] = str(tls.key)
    zenoh_file.write_text(json.dumps({"transport": {"link": {"tls": link}}}))
    env = {
        "PRIORMAP_MAPTILE_GRPC_TLS_CERT_FILE": str(tls.cert),
        "PRIORMAP_MAPTILE_GRPC_TLS_KEY_FILE": str(tls.key),
        "PRIORMAP_MAPTILE_GRPC_TLS_CLIENT_CA_FILE": str(tls.ca),
        "PRIORMAP_MAPTILE_ZENOH_CONFIG_FILE": str(zenoh_file),
    }
    client_tls = ClientTls(str(tls.ca), str(tls.cert), str(tls.key))
    with maptile_process(
        root / "map.zarr", root, env=env, tls=client_tls, zenoh_link="tls", flight=True
    ) as mp:
        with MapTileClient(mp.grpc_target, tls=client_tls) as client:
            meta, layers = synthetic_traversal(0, city="PIT", points_per_tile=200)
            client.ingest_traversal(meta, layers)
        yield mp, tls


def test_grpc_needs_tls_and_a_client_certificate(tls_server):
    server, tls = tls_server
    with MapTileClient(server.grpc_target, tls=ClientTls(str(tls.ca), str(tls.cert), str(tls.key))) as client:
        assert client.get_patch(QUERY).point_count > 0
    for plain in (None, ClientTls(str(tls.ca))):  # plaintext, and TLS without a client certificate
        with (
            MapTileClient(server.grpc_target, tls=plain, timeout_s=5, retries=0) as client,
            pytest.raises(ServiceUnavailable) as err,
        ):
            client.list_traversals()
        assert err.value.field == grpc.StatusCode.UNAVAILABLE.name


def test_flight_needs_tls_and_a_client_certificate(tls_server):
    from priormap_client.flight import FlightPatchClient

    server, tls = tls_server
    client_tls = ClientTls(str(tls.ca), str(tls.cert), str(tls.key))
    with (
        FlightPatchClient(server.flight_location, tls=client_tls) as flight,
        MapTileClient(server.grpc_target, tls=client_tls) as grpc_client,
    ):
        patch, expected = flight.get_patch(QUERY), grpc_client.get_patch(QUERY)
    assert patch.point_count == expected.point_count > 0
    assert all(np.array_equal(patch.columns[n], a) for n, a in expected.columns.items())
    plain = server.flight_location.replace("grpc+tls", "grpc+tcp")
    for location, client_side in ((plain, None), (server.flight_location, ClientTls(str(tls.ca)))):
        with (
            FlightPatchClient(location, tls=client_side, timeout_s=5) as flight,
            pytest.raises(ServiceUnavailable),
        ):
            flight.get_patch(QUERY)


def _session(endpoint, tls):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if tls is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls.ca)))
    return zenoh.open(conf)


def test_zenoh_patch_queries_are_answered_over_tls_only(tls_server):
    server, tls = tls_server
    payload = wire.query_to_proto(QUERY).SerializeToString()
    with _session(server.zenoh_endpoint, tls) as session:
        time.sleep(0.5)
        replies = list(session.get(keys.PATCH_QUERYABLE, payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is not None
    with _session(server.zenoh_endpoint.replace("tls/", "tcp/"), None) as plain:
        time.sleep(0.5)
        assert list(plain.get(keys.PATCH_QUERYABLE, payload=payload, timeout=2.0)) == []
