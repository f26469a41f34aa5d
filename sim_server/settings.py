"""How one sim server process runs: address, threads, limits."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from shared_schemas.config import EnvConfig

DEFAULT_PORT = 8100
LOOPBACK_HOSTS = ("127.0.0.1", "localhost")


class SimServerSettings(BaseModel):
    """Defaults bind to loopback only: serving other hosts is a deliberate ``--host``."""

    model_config = ConfigDict(extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(DEFAULT_PORT, ge=0, le=65535)
    threads: int = Field(8, ge=1, le=256, description="gunicorn gthread threads")
    max_envs: int = Field(64, ge=1, le=4096)
    env_ttl_s: float = Field(900.0, gt=0.0, description="idle envs are closed after this")
    reap_interval_s: float = Field(5.0, gt=0.0)
    max_body_bytes: int = Field(1 << 20, ge=1024, description="larger bodies get 413")
    max_batch: int = Field(256, ge=1, le=1024, description="items in one POST /v1/step")
    mavlink: list[str] = Field(
        default_factory=list,
        description="MAVLink vehicle links opened at start, each on a new env "
        "(udpout:HOST:PORT, udpin:HOST:PORT, tcpin:HOST:PORT)",
    )
    mavlink_env: EnvConfig | None = Field(
        None, description="config of those envs; default: sim_server.mavlink_vehicle's"
    )
    mavlink_speedup: float = Field(1.0, gt=0.0, le=20.0, description="sim s per wall s")
    mavlink_seed: int | None = Field(None, ge=0, description="seed of their first episode")
    mavlink_hosts: list[str] = Field(
        default_factory=lambda: list(LOOPBACK_HOSTS),
        description="hosts a client may attach a vehicle link to over REST "
        "(POST /v1/envs/{id}/mavlink): loopback unless told otherwise",
    )
