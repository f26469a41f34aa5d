"""How one detector service runs: address, processes, threads, limits, weights."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

DEFAULT_PORT = 8200
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "detector.pt"
"""The shipped weights, found beside the package whatever the working directory."""


class DetectorServerSettings(BaseModel):
    """Defaults bind to loopback only: serving other hosts is a deliberate ``--host``.

    The limits bound memory before any decoding: a body is refused above
    ``max_body_bytes`` (413) and an image whose header declares more than
    ``max_pixels`` pixels is refused before it is decompressed (413), so a small
    PNG that inflates to 50 MP cannot exhaust the worker.
    """

    model_config = ConfigDict(extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(DEFAULT_PORT, ge=0, le=65535)
    weights: Path = DEFAULT_WEIGHTS
    workers: int = Field(1, ge=1, le=64, description="gunicorn worker processes")
    threads: int = Field(4, ge=1, le=256, description="gunicorn gthread threads per worker")
    torch_threads: int = Field(1, ge=1, le=256, description="torch intra-op threads per worker")
    max_body_bytes: int = Field(16 << 20, ge=1024, description="larger bodies get 413")
    max_pixels: int = Field(
        2048 * 2048, ge=64, description="largest width x height of one image (413 above)"
    )
    max_batch: int = Field(64, ge=1, le=1024, description="frames in one POST /v1/detect/batch")
