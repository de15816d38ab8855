"""Typed settings of the map-builder worker (environment prefix PRIORMAP_MAPBUILDER_)."""

from __future__ import annotations

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class MapBuilderSettings(BaseSettings):
    """Every knob of the worker; secrets are SecretStr and never logged."""

    model_config = SettingsConfigDict(env_prefix="PRIORMAP_MAPBUILDER_", extra="forbid")

    nats_url: str = Field(
        "nats://127.0.0.1:4222",
        min_length=1,
        description="NATS JetStream server(s) of the job queue, comma-separated (nats:// or tls://)",
    )
    nats_token: SecretStr = Field(SecretStr(""), description="NATS authentication token (empty: none)")
    nats_creds_file: str = Field("", description="NATS credentials file (user JWT and NKey seed)")
    nats_tls_ca_file: str = Field("", description="PEM CA of the NATS servers' certificates")
    nats_tls_cert_file: str = Field("", description="PEM client certificate for NATS (mutual TLS)")
    nats_tls_key_file: str = Field("", description="PEM private key of nats_tls_cert_file")
    nats_stream: str = Field(
        "PRIORMAP_MAPBUILDER_JOBS", pattern=r"^[A-Za-z0-9_-]+$", description="JetStream work-queue stream"
    )
    nats_consumer: str = Field(
        "builders", pattern=r"^[A-Za-z0-9_-]+$", description="durable pull consumer every worker shares"
    )
    nats_bucket: str = Field(
        "priormap_mapbuilder_jobs", pattern=r"^[A-Za-z0-9_-]+$", description="KV bucket of job records"
    )
    nats_replicas: int = Field(1, ge=1, le=5, description="copies of the stream and bucket (3 on a cluster)")
    nats_connect_timeout_s: float = Field(30.0, gt=0, description="how long the first connection may take")
    nats_op_timeout_s: float = Field(10.0, gt=0, description="time limit of one queue operation")
    duplicate_window_s: float = Field(
        120.0, gt=0, description="the stream's message-id de-duplication window"
    )
    job_record_ttl_s: float = Field(0.0, ge=0, description="job records untouched this long expire (0: kept)")
    worker_enabled: bool = Field(
        True, description="run jobs (false: an API replica that only submits and answers queries)"
    )
    data_roots: list[str] = Field(
        default_factory=lambda: ["./data"],
        min_length=1,
        description="drives in requests must lie under one of these",
    )
    cities: list[str] = Field(default_factory=list, description="accepted city codes (empty: any)")
    pca_dir: str = Field("./data/pca", description="versioned PCA bases (<version>.npz)")
    maptile_target: str = "127.0.0.1:50051"
    detect_changes: bool = Field(
        True, description="compare each drive with the served prior and commit the changes it finds"
    )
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

    poll_interval_s: float = Field(1.0, gt=0, description="how long one pull from the queue waits for a job")
    heartbeat_interval_s: float = Field(
        2.0, gt=0, description="in-progress acks of a running job (its lease renewals)"
    )
    lease_timeout_s: float = Field(
        30.0, gt=0, description="the consumer's ack wait: a job without heartbeat this long is redelivered"
    )
    max_attempts: int = Field(3, ge=1, description="runs of one job before it fails (max_deliver - 1)")
    retry_delay_s: float = Field(
        5.0, ge=0, description="delay before a job whose map-tile service was unavailable runs again"
    )

    default_reconstruction: str = Field("planesweep", pattern="^(planesweep|pi3x|oracle)$")
    default_features: str = Field("none", pattern="^(none|oracle-semantic|dinov3)$")
    pi3x_weights: str = ""
    dinov3_weights: str = ""
    device: str = "cpu"
    threads: int = Field(
        0, ge=0, le=256, description="compute threads of torch and the voxel grid (0: every CPU it has)"
    )
    descriptor_dim: int = Field(64, ge=0, le=1024)
    planesweep_planes: int = Field(128, ge=3)
    min_consistent_views: int = Field(
        1, ge=0, description="keep points that this many neighbouring views confirm (0: no check)"
    )
    grace_s: float = Field(5.0, ge=0)

    @model_validator(mode="after")
    def _lease_outlasts_heartbeats(self) -> MapBuilderSettings:
        if self.heartbeat_interval_s >= self.lease_timeout_s:
            raise ValueError("heartbeat_interval_s must be shorter than lease_timeout_s")
        return self


def load_settings(**overrides: object) -> MapBuilderSettings:
    """Settings from the environment, with explicit overrides (None means not given)."""
    clean = {k: v for k, v in overrides.items() if v is not None}
    return MapBuilderSettings(**clean)  # type: ignore[arg-type]  # pydantic validates the values
