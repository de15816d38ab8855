"""Typed settings of the perception service (environment prefix PRIORMAP_PERCEPTION_)."""

from __future__ import annotations

import math

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from priormap.retrieval import check_merge_voxel_m

# L-infinity half width that covers the +-51.2 m BEV grid at any heading.
DEFAULT_PRIOR_RANGE_M = 51.2 * math.sqrt(2.0) + 0.1


class PerceptionSettings(BaseSettings):
    """Every knob of the service; secrets are SecretStr and never logged."""

    model_config = SettingsConfigDict(env_prefix="PRIORMAP_PERCEPTION_", extra="forbid")

    checkpoint: str = Field("", description="path of a trained checkpoint (priormap train)")
    device: str = Field("auto", pattern=r"^(auto|cpu|cuda(:\d+)?)$")
    threads: int = Field(
        0, ge=0, description="torch intra-op threads (0: half the CPUs this process may use, at least 1)"
    )

    maptile: str = Field("127.0.0.1:50051", description="gRPC address of the map-tile service")
    maptile_token: SecretStr = SecretStr("")
    maptile_tls_ca_file: str = Field("", description="PEM CA of the map-tile service's TLS certificate")
    maptile_timeout_s: float = Field(5.0, gt=0)
    maptile_retry_s: float = Field(2.0, ge=0, description="pause after a failure before trying again")
    prior_range_m: float = Field(DEFAULT_PRIOR_RANGE_M, gt=0, le=500)
    cache_margin_m: float = Field(30.0, ge=0, description="tiles kept beyond the prior range")
    merged_tiles: bool = Field(
        False,
        description="cache compacted tiles as their merged layer (far fewer points); a query that excludes "
        "a traversal it merges (a replayed drive of the map) is asked of the map-tile service instead",
    )
    prior_merge_voxel_m: float = Field(
        0.0,
        ge=0,
        le=10,
        description="merge each prior patch into voxels of this edge before the model reads it (0: the "
        "points as stored); the model's map-encoder voxel (0.2 m) makes the prior cost the same at any "
        "number of traversals",
    )

    grpc_host: str = "127.0.0.1"
    grpc_port: int = Field(50061, ge=0, le=65535)
    grpc_tls_cert_file: str = Field("", description="PEM certificate: gRPC over TLS (with its key)")
    grpc_tls_key_file: str = Field("", description="PEM private key of grpc_tls_cert_file")
    grpc_tls_client_ca_file: str = Field(
        "", description="PEM CA: clients must present a certificate it signed (mutual TLS)"
    )
    http_host: str = "127.0.0.1"
    http_port: int = Field(8082, ge=0, le=65535)
    zenoh_enabled: bool = True
    zenoh_mode: str = Field("peer", pattern="^(peer|client)$")
    zenoh_connect: list[str] = Field(default_factory=list)
    zenoh_listen: list[str] = Field(default_factory=list)
    zenoh_multicast_scouting: bool = False
    zenoh_config_file: str = Field("", description="Zenoh JSON5 file under the settings above (TLS, ACL)")

    token: SecretStr = Field(SecretStr(""), description="required for inference calls when set")
    event_token: SecretStr = Field(
        SecretStr(""),
        description="the map-tile service's event key: tile events without its signature are dropped",
    )
    max_batch: int = Field(4, ge=1, le=64)
    batch_timeout_ms: float = Field(10.0, ge=0, description="how long a request waits for others to batch")
    score_threshold: float = Field(0.05, ge=0, le=1)
    box_quality_power: float = Field(
        1.0, ge=0, le=10, description="box score = class probability x centerness ** power (SparseDrive: 1)"
    )
    box_nms_radius_m: float = Field(
        0.0,
        ge=0,
        le=50,
        description="drop a box this near a better box of its class (0: off, as SparseDrive)",
    )
    box_nms_size_scale: float = Field(
        0.0, ge=0, le=10, description="widen that radius to this x half of the better box's larger extent"
    )
    box_max_boxes: int = Field(
        0, ge=0, le=10_000, description="(anchor, class) pairs kept before suppression (0: the model's)"
    )
    box_fuse_centers: float = Field(
        0.0, ge=0, le=1, description="move a kept box this far to the mean centre of the boxes it suppressed"
    )
    box_vote: float = Field(
        0.0, ge=0, le=1, description="let the boxes a kept box suppressed raise its score (1: a noisy-or)"
    )
    max_message_bytes: int = Field(
        64 << 20, ge=1 << 20, description="largest gRPC message and REST body (REST answers 413 above)"
    )
    max_image_pixels: int = Field(
        4096 * 4096, ge=1, description="a JPEG whose header declares more pixels is refused undecoded"
    )
    decode_threads: int = Field(
        2, ge=1, le=64, description="frames decoded at once, off the event loop; later frames wait"
    )
    max_streams: int = Field(
        64, ge=1, description="concurrent PerceiveStream calls; one more gets RESOURCE_EXHAUSTED"
    )
    stream_gap_s: float = Field(2.0, gt=0, description="a longer gap restarts a stream's temporal state")
    grace_s: float = Field(5.0, ge=0)

    @field_validator("prior_merge_voxel_m")
    @classmethod
    def _merge_voxel(cls, value: float) -> float:
        return check_merge_voxel_m(value)  # as the map-tile service checks a query


def load_settings(**overrides: object) -> PerceptionSettings:
    """Settings from the environment, with explicit overrides (e.g. from the command line)."""
    clean = {k: v for k, v in overrides.items() if v is not None}
    return PerceptionSettings(**clean)  # type: ignore[arg-type]  # pydantic validates the values
