"""What ``chaser train`` takes from the environment: where the sims are, the run's size.

The trainer's container is configured like the services (``shared_schemas.env_settings``):
``CHASER_SIMS`` (comma-separated; ``dns+http://sim:8100`` for every replica of a
name, see ``trainer_client.discovery``), ``CHASER_SIMS_MIN`` and ``CHASER_SIMS_WAIT_S``
(how many to wait for, how long), ``CHASER_TOKEN`` (read by the clients themselves),
and ``CHASER_TRAIN_<FIELD>`` for the run: ``CHASER_TRAIN_ENVS``, ``CHASER_TRAIN_STEPS``,
``CHASER_TRAIN_OUT``, ``CHASER_TRAIN_SEED``, ``CHASER_TRAIN_DEVICE``, ``CHASER_TRAIN_THREADS``,
``CHASER_TRAIN_CONFIG``. Flags beat the
environment, which beats ``--config`` and the defaults.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import ConfigDict, Field, SecretStr

from shared_schemas.auth import TOKEN_ENV
from shared_schemas.env_settings import EnvSettings

ENV_PREFIX = "CHASER_TRAIN_"
SIMS_ENV = "CHASER_SIMS"
ENV_ALIASES = {
    "sims": SIMS_ENV,
    "sims_min": "CHASER_SIMS_MIN",
    "sims_wait_s": "CHASER_SIMS_WAIT_S",
    "token": TOKEN_ENV,
}
DEPLOY_FIELDS = ("sims", "token", "out")
"""What a deployment must set: where the sims are, the token, where the run is kept."""


class TrainerSettings(EnvSettings):
    """The environment's part of a training run; ``None`` leaves the field to the config."""

    env_prefix = ENV_PREFIX
    env_aliases = ENV_ALIASES

    model_config = ConfigDict(extra="forbid")

    sims: list[str] = Field(
        default_factory=list, description="sim URLs or dns+http://NAME:PORT specs"
    )
    sims_min: int = Field(1, ge=1, le=4096, description="sims to wait for at start")
    sims_wait_s: float = Field(0.0, ge=0.0, le=3600.0, description="how long to wait for them")
    token: SecretStr | None = Field(None, description="bearer token the clients send")
    envs: int | None = Field(None, ge=1, le=1024)
    steps: int | None = Field(None, ge=1)
    out: Path | None = None
    seed: int | None = Field(None, ge=0)
    device: str | None = Field(None, description="torch device: cpu, or cuda in the CUDA image")
    threads: int | None = Field(None, ge=1, le=256, description="torch CPU threads")
    config: Path | None = Field(None, description="a TrainConfig JSON file")

    def run_fields(self) -> dict[str, Any]:
        """The TrainConfig fields this environment sets."""
        fields = {
            "envs": self.envs,
            "steps": self.steps,
            "out": self.out,
            "seed": self.seed,
            "device": self.device,
            "threads": self.threads,
        }
        return {k: v for k, v in fields.items() if v is not None}
