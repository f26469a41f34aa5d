"""How one sim server process runs: address, threads, limits, token, detector.

Every scalar field can also come from the environment (``shared_schemas.env_settings``):
``CHASER_SIM_<FIELD>`` (``CHASER_SIM_HOST``, ``CHASER_SIM_PORT``, ``CHASER_SIM_THREADS``,
...), plus the shared ``CHASER_TOKEN`` and ``CHASER_DETECTOR_URL``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import ConfigDict, Field, SecretStr

from shared_schemas.auth import TOKEN_ENV
from shared_schemas.config import HTTP_URL_PATTERN, EnvConfig
from shared_schemas.env_settings import EnvSettings

DEFAULT_PORT = 8100
LOOPBACK_HOSTS = ("127.0.0.1", "localhost")
ENV_PREFIX = "CHASER_SIM_"
DETECTOR_URL_ENV = "CHASER_DETECTOR_URL"
ENV_ALIASES = {"token": TOKEN_ENV, "detector_url": DETECTOR_URL_ENV}
DEPLOY_FIELDS = ("host", "port", "token", "detector_url")
"""What a deployment must set: where the server listens, its token, where its detector is."""


class SimServerSettings(EnvSettings):
    """Defaults bind to loopback only: serving other hosts is a deliberate ``--host``."""

    env_prefix = ENV_PREFIX
    env_aliases = ENV_ALIASES

    model_config = ConfigDict(extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(DEFAULT_PORT, ge=0, le=65535)
    threads: int = Field(8, ge=1, le=256, description="app threads of the one worker process")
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
    mavlink_speedup: float = Field(1.0, ge=0.01, le=20.0, description="sim s per wall s")
    mavlink_seed: int | None = Field(None, ge=0, description="seed of their first episode")
    mavlink_hosts: list[str] = Field(
        default_factory=lambda: list(LOOPBACK_HOSTS),
        description="hosts a client may attach a vehicle link to over REST "
        "(POST /v1/envs/{id}/mavlink): loopback unless told otherwise",
    )
    token: SecretStr | None = Field(
        None, description="shared bearer token required on every endpoint but /healthz, /view"
    )
    detector_url: str | None = Field(
        None,
        max_length=2048,
        pattern=HTTP_URL_PATTERN,
        description="detector service for envs in 'detector' mode whose config names none",
    )
    graceful_timeout_s: int = Field(
        30, ge=1, le=3600, description="on SIGTERM, seconds in-flight requests get to finish"
    )
    access_log: bool = Field(False, description="one log line per request, with its id")
    step_routes: Literal["wsgi", "flask"] = Field(
        "wsgi",
        description="who answers the step routes: the plain WSGI layer in front of Flask "
        "(sim_server.step_routes, the fast path) or Flask itself (to compare, or to put "
        "Flask middleware in front of every route)",
    )
