"""Trainer-side speeds, side by side in one run; prints one JSON object.

* DDPG updates/s at batch 128 (the default 256-256 networks), 1 and 2 torch threads;
* the client's own cost per env step: building the batched request and parsing the
  reply (captured from a real server) with the shared models, no network;
* the whole training loop against one local sim server (4 envs): transitions/s with
  one update per transition, the env step overlapped with the updates.

Usage: ``python bench/trainer_throughput.py [--updates 300] [--loop-steps 3000]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shared_schemas.config import EnvConfig
from shared_schemas.sim import BatchStepItem, BatchStepRequest, BatchStepResponse
from trainer_client.ddpg import DDPG, DDPGConfig
from trainer_client.local_server import LocalSimServer
from trainer_client.replay import ReplayBuffer
from trainer_client.sim_client import SimClient
from trainer_client.training import TrainConfig, Trainer


def updates_per_s(threads: int, updates: int) -> float:
    torch.set_num_threads(threads)
    agent = DDPG(DDPGConfig(), history=5)
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(20_000, (5, 8), 4)
    n = 10_000
    buffer.add(
        rng.random((n, 5, 8)),
        rng.uniform(-1, 1, (n, 4)),
        rng.random(n),
        rng.random((n, 5, 8)),
        np.zeros(n),
    )
    for _ in range(20):
        agent.update(buffer.sample(128, rng))
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(buffer.sample(128, rng))
    return updates / (time.perf_counter() - start)


def client_cost_us(url: str, envs: int, repeats: int = 2000) -> dict[str, float]:
    """Microseconds per env step spent building and parsing batched bodies."""
    with SimClient(url) as client:
        ids = [client.create_env(EnvConfig()).env_id for _ in range(envs)]
        for env_id in ids:
            client.reset(env_id)
        actions = {i: [0.1, 0.0, 0.0, 0.0] for i in ids}
        body = BatchStepRequest(
            items=[BatchStepItem(env_id=k, action=a) for k, a in actions.items()]
        )
        _, _, reply = client.request(
            "POST", "/v1/step", body.model_dump_json().encode(), "application/json"
        )
        for env_id in ids:
            client.delete_env(env_id)
    start = time.perf_counter()
    for _ in range(repeats):
        items = [BatchStepItem(env_id=k, action=a) for k, a in actions.items()]
        BatchStepRequest(items=items).model_dump_json(exclude_none=True).encode()
    build = (time.perf_counter() - start) / repeats / envs * 1e6
    start = time.perf_counter()
    for _ in range(repeats):
        BatchStepResponse.model_validate_json(reply)
    parse = (time.perf_counter() - start) / repeats / envs * 1e6
    return {"build_us": round(build, 1), "parse_us": round(parse, 1), "reply_bytes": len(reply)}


def training_loop(url: str, steps: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        config = TrainConfig(
            sims=[url],
            envs=4,
            steps=steps,
            out=Path(tmp),
            tensorboard=False,
            progress=False,
            ddpg=DDPGConfig(warmup_steps=500, critic_warmup_updates=0),
        )
        trainer = Trainer(config)
        start = time.perf_counter()
        summary = trainer.train()
        wall = time.perf_counter() - start
    return {
        "transitions_per_s": round(steps / wall, 1),
        "updates": summary["updates"],
        "updates_per_s": round(summary["updates"] / wall, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--updates", type=int, default=300)
    parser.add_argument("--loop-steps", type=int, default=3000)
    args = parser.parse_args()
    result: dict[str, Any] = {
        "machine": f"{platform.machine()}, Python {platform.python_version()}",
        "torch": torch.__version__,
    }
    one, two = updates_per_s(1, args.updates), updates_per_s(2, args.updates)
    result["ddpg_updates_per_s"] = {"threads_1": round(one, 1), "threads_2": round(two, 1)}
    result["ddpg_updates_ratio_2_to_1"] = round(two / one, 2)
    torch.set_num_threads(1)
    with LocalSimServer() as url:
        result["client_cost_per_step"] = {f"batch_{n}": client_cost_us(url, n) for n in (1, 4, 16)}
        result["training_loop_4_envs"] = training_loop(url, args.loop_steps)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
