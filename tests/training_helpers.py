"""A training run small enough for a test: tiny nets, short warm-ups, frequent saves."""

from __future__ import annotations

from pathlib import Path

from trainer_client.ddpg import DDPGConfig
from trainer_client.training import TrainConfig


def tiny_train_config(
    out: Path, sims: list[str], steps: int, seed: int = 3, **fields: object
) -> TrainConfig:
    ddpg = DDPGConfig(
        hidden=[32, 32],
        batch_size=16,
        warmup_steps=32,
        buffer_size=5000,
        critic_warmup_updates=10,
    )
    return TrainConfig(
        sims=sims,
        envs=2,
        steps=steps,
        out=out,
        seed=seed,
        threads=1,
        checkpoint_every=100,
        log_every=50,
        tensorboard=False,
        progress=False,
        ddpg=ddpg,
        **fields,  # type: ignore[arg-type]
    )
