"""Typed settings of the map-tile service (environment prefix PRIORMAP_MAPTILE_)."""

from __future__ import annotations

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from priormap.mapformat import MAX_ABS_COORD_M


class MapTileSettings(BaseSettings):
    """Every knob of the service; secrets are SecretStr and never logged."""

    model_config = SettingsConfigDict(env_prefix="PRIORMAP_MAPTILE_", extra="forbid")

    store: str = Field("./data/map.zarr", description="local directory or s3://bucket/prefix")
    descriptor_dim: int = Field(
        64, ge=0, le=1024, description="D of a new store (an existing store keeps its own)"
    )
    s3_endpoint_url: str = ""
    s3_access_key: SecretStr = SecretStr("")
    s3_secret_key: SecretStr = SecretStr("")
    s3_region: str = ""

    grpc_host: str = "127.0.0.1"
    grpc_port: int = Field(50051, ge=0, le=65535)
    grpc_tls_cert_file: str = Field("", description="PEM certificate: gRPC over TLS (with its key)")
    grpc_tls_key_file: str = Field("", description="PEM private key of grpc_tls_cert_file")
    grpc_tls_client_ca_file: str = Field(
        "", description="PEM CA: clients must present a certificate it signed (mutual TLS)"
    )
    flight_enabled: bool = Field(
        False, description="serve patches over Arrow Flight too (DoGet, the bulk path; needs pyarrow)"
    )
    flight_host: str = "127.0.0.1"
    flight_port: int = Field(50053, ge=0, le=65535, description="Arrow Flight port (TLS as gRPC's)")
    http_host: str = "127.0.0.1"
    http_port: int = Field(8081, ge=0, le=65535)
    zenoh_enabled: bool = True
    zenoh_mode: str = Field("peer", pattern="^(peer|client|router)$")
    zenoh_connect: list[str] = Field(default_factory=list, description="e.g. tcp/10.0.0.5:7447")
    zenoh_listen: list[str] = Field(default_factory=list)
    zenoh_multicast_scouting: bool = False
    zenoh_config_file: str = Field("", description="Zenoh JSON5 file under the settings above (TLS, ACL)")

    write_token: SecretStr = Field(SecretStr(""), description="required for writes and deletes when set")
    read_token: SecretStr = Field(
        SecretStr(""), description="required for reads when set (gRPC/REST header, Zenoh query attachment)"
    )
    event_token: SecretStr = Field(
        SecretStr(""),
        description="HMAC key of tile events: signs those published, drops unsigned ones received",
    )

    cache_bytes: int = Field(1 << 30, ge=0, description="byte budget of decoded layers")
    max_message_bytes: int = Field(64 << 20, ge=1 << 20, description="gRPC send/receive limit per message")
    chunk_bytes: int = Field(4 << 20, ge=64 << 10, description="column chunk size in streams")
    max_sessions: int = Field(1024, ge=1, description="write sessions open at once (BeginTraversal)")
    max_uploads: int = Field(16, ge=1, description="layer uploads (PutLayer streams) in progress at once")
    max_uploads_per_session: int = Field(4, ge=1, description="layer uploads in progress per write session")
    upload_buffer_bytes: int = Field(
        1 << 30,
        ge=1 << 20,
        description="layer bytes buffered over all uploads in progress (and largest layer)",
    )
    exclude_window_s: float = Field(120.0, ge=0)
    max_range_m: float = Field(
        500.0, gt=0, le=MAX_ABS_COORD_M, description="largest L-infinity half width a patch query may ask"
    )
    cities: list[str] = Field(default_factory=list, description="cities accepted for writes (empty: any)")
    refresh_interval_s: float = Field(
        10.0, ge=0, description="catalog reload period (other replicas' commits)"
    )
    event_refresh_interval_s: float = Field(
        1.0, ge=0, description="least time between two catalog reloads caused by tile events"
    )
    gc_grace_s: float = Field(3600.0, ge=0, description="age before an unreferenced layer is deleted")
    compact_interval_s: float = Field(
        0.0,
        ge=0,
        description="period of tile compaction (merged layers; 0: off, `priormap compact` still works)",
    )
    compact_min_new_layers: int = Field(
        4,
        ge=1,
        description="layers a tile's merged layer does not cover that make the periodic task compact it",
    )
    use_merged_layers: bool = Field(
        True, description="read merged layers where a query allows (False: always the traversal layers)"
    )
    grace_s: float = Field(5.0, ge=0, description="shutdown grace period of in-flight calls")

    @field_validator("cities")
    @classmethod
    def _upper(cls, value: list[str]) -> list[str]:
        return [c.strip() for c in value if c.strip()]


def load_settings(**overrides: object) -> MapTileSettings:
    """Settings from the environment, with explicit overrides (e.g. from the command line)."""
    clean = {k: v for k, v in overrides.items() if v is not None}
    return MapTileSettings(**clean)  # type: ignore[arg-type]  # pydantic validates the values
