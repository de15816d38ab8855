"""The committed protobuf/gRPC stubs are what the pinned generator makes from proto/."""

from __future__ import annotations

from priormap import protogen


def test_committed_stubs_are_fresh():
    assert protogen.stale_files() == [], "run `make stubs` and commit the result"
