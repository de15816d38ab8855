"""Typed settings of the map-builder worker (environment prefix PRIORMAP_MAPBUILDER_)."""

from __future__ import annotations

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class MapBuilderSettings(BaseSettings):
    """Every knob of the worker; secrets are SecretStr and never logged."""

    model_config = SettingsConfigDict(env_prefix="PRIORMAP_MAPBUILDER_", extra="forbid")

    jobs_dir: str = Field("./data/jobs", description="durable job directory, shared by every worker")
    data_roots: list[str] = Field(
        default_factory=lambda: ["./data"],
        min_length=1,
        description="drives in requests must lie under one of these",
    )
    cities: list[str] = Field(default_factory=list, description="accepted city codes (empty: any)")
    pca_dir: str = Field("./data/pca", description="versioned PCA bases (<version>.npz)")
    maptile_target: str = "127.0.0.1:50051"
    maptile_token: SecretStr = SecretStr("")
    maptile_tls_ca_file: str = Field("", description="PEM CA of the map-tile service's TLS certificate")
    worker_id: str = Field("", description="name in job records and events (default: host-pid)")

    grpc_host: str = "127.0.0.1"
    grpc_port: int = Field(50053, ge=0, le=65535)
    grpc_enabled: bool = True
    grpc_tls_cert_file: str = Field("", description="PEM certificate: gRPC over TLS (with its key)")
    grpc_tls_key_file: str = Field("", description="PEM private key of grpc_tls_cert_file")
    grpc_tls_client_ca_file: str = Field(
        "", description="PEM CA: clients must present a certificate it signed (mutual TLS)"
    )
    submit_token: SecretStr = Field(SecretStr(""), description="required for submit/cancel when set")
    read_token: SecretStr = Field(SecretStr(""), description="required for job reads when set")

    zenoh_enabled: bool = True
    zenoh_mode: str = Field("peer", pattern="^(peer|client|router)$")
    zenoh_connect: list[str] = Field(default_factory=list)
    zenoh_listen: list[str] = Field(default_factory=list)
    zenoh_multicast_scouting: bool = False
    zenoh_config_file: str = Field("", description="Zenoh JSON5 file under the settings above (TLS, ACL)")
    zenoh_max_submission_bytes: int = Field(
        64 << 10, ge=1 << 10, description="a larger Zenoh submission is rejected unread"
    )
    zenoh_inbox_size: int = Field(
        256, ge=1, description="Zenoh submissions waiting for the submission thread; more are rejected"
    )
    health_check_interval_s: float = Field(
        1.0, gt=0, description="how often health checks that the worker and submission threads run"
    )

    poll_interval_s: float = Field(1.0, gt=0, description="how often an idle worker looks for jobs")
    heartbeat_interval_s: float = Field(2.0, gt=0)
    lease_timeout_s: float = Field(
        30.0, gt=0, description="a running job without heartbeat this long is retried"
    )
    max_attempts: int = Field(3, ge=1)

    default_reconstruction: str = Field("planesweep", pattern="^(planesweep|pi3x|oracle)$")
    default_features: str = Field("none", pattern="^(none|oracle-semantic|dinov3)$")
    pi3x_weights: str = ""
    dinov3_weights: str = ""
    device: str = "cpu"
    descriptor_dim: int = Field(64, ge=0, le=1024)
    planesweep_planes: int = Field(128, ge=3)
    min_consistent_views: int = Field(
        1, ge=0, description="keep points that this many neighbouring views confirm (0: no check)"
    )
    grace_s: float = Field(5.0, ge=0)


def load_settings(**overrides: object) -> MapBuilderSettings:
    """Settings from the environment, with explicit overrides (None means not given)."""
    clean = {k: v for k, v in overrides.items() if v is not None}
    return MapBuilderSettings(**clean)  # type: ignore[arg-type]  # pydantic validates the values
