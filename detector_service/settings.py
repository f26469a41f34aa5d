"""How one detector service runs: address, processes, threads, limits, weights, token.

Every scalar field can also come from the environment (``shared_schemas.env_settings``):
``CHASER_DETECTOR_<FIELD>`` (``CHASER_DETECTOR_HOST``, ``CHASER_DETECTOR_PORT``,
``CHASER_DETECTOR_WEIGHTS``, ...) and the shared ``CHASER_TOKEN``.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import ConfigDict, Field, SecretStr

from detector_service.cpu import RequestedPrecision
from shared_schemas.auth import TOKEN_ENV
from shared_schemas.detector import RequestedRuntime
from shared_schemas.env_settings import EnvSettings

DEFAULT_PORT = 8200
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "detector.pt"
"""The shipped weights, found beside the package whatever the working directory."""
ENV_PREFIX = "CHASER_DETECTOR_"
ENV_ALIASES = {"token": TOKEN_ENV}
DEPLOY_FIELDS = ("host", "port", "token")
"""What a deployment must set: where the service listens and its token."""


class DetectorServerSettings(EnvSettings):
    """Defaults bind to loopback only: serving other hosts is a deliberate ``--host``.

    The limits bound memory before any decoding: a body is refused above
    ``max_body_bytes`` (413) and an image whose header declares more than
    ``max_pixels`` pixels is refused before it is decompressed (413), so a small
    PNG that inflates to 50 MP cannot exhaust the worker.
    """

    env_prefix = ENV_PREFIX
    env_aliases = ENV_ALIASES

    model_config = ConfigDict(extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(DEFAULT_PORT, ge=0, le=65535)
    weights: Path = DEFAULT_WEIGHTS
    workers: int = Field(1, ge=1, le=64, description="worker processes")
    threads: int = Field(4, ge=1, le=256, description="app threads per worker")
    torch_threads: int = Field(1, ge=1, le=256, description="torch intra-op threads per worker")
    max_body_bytes: int = Field(16 << 20, ge=1024, description="larger bodies get 413")
    max_pixels: int = Field(
        2048 * 2048, ge=64, description="largest width x height of one image (413 above)"
    )
    max_batch: int = Field(64, ge=1, le=1024, description="frames in one POST /v1/detect/batch")
    token: SecretStr | None = Field(
        None, description="shared bearer token required on every endpoint but /healthz"
    )
    graceful_timeout_s: int = Field(
        15, ge=1, le=3600, description="on SIGTERM, seconds in-flight requests get to finish"
    )
    access_log: bool = Field(False, description="one log line per request, with its id")
    edge_head: bool = Field(
        True,
        description="snap small boxes to whole pixels with the weights' edge head, where "
        "they have one (about 0.3 ms a frame with a box); off for the least latency",
    )
    crop_stage: bool = Field(
        True,
        description="score and box the best peaks again with the weights' crop stage, "
        "where they have one (a fraction of a millisecond a window); off for the least "
        "latency, at the one-stage detection rate",
    )
    precision: RequestedPrecision = Field(
        "auto",
        description="the convolutions' arithmetic: auto is bf16 where the CPU has it natively "
        "(avx512_bf16 or amx_bf16; 0.58-0.79x float32's time, the same detection rate), "
        "else fp32",
    )
    runtime: RequestedRuntime = Field(
        "auto",
        description="what runs the compiled graphs: auto is onnxruntime in fp32 where it is "
        "installed (0.56-0.63x the TorchScript graphs' time on one AVX2 core, the same "
        "boxes), else torch",
    )
