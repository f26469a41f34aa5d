"""Sim throughput, side by side in one run: in-process vs HTTP (single, batched).

Prints one JSON object (each HTTP figure in JSON and in MessagePack bodies). The env
is the default (oracle observations, 640x480 camera intrinsics, dt 0.1 s, physics
240 Hz); actions are seeded random.
Ratios are the figures to compare across machines: this machine is noisy, and its
speed drifts by ±20 % within minutes, so the measurements run in ``--rounds``
alternating rounds (in process, then over HTTP, then again): each ratio and overhead
is the median of the rounds' own (paired) values, each steps/s figure the median of
its rounds. Measuring in process once and then over HTTP for a minute read a batched
ratio anywhere from 0.63 to 0.82 on the same hour's machine.

A second server, started with ``--step-routes flask``, takes the same HTTP rounds
(``step_routes_through_flask``): what the plain-WSGI step routes
(``sim_server.step_routes``) save against Flask's own.

    python bench/sim_throughput.py [--steps N] [--batch 16] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Literal

import numpy as np
import requests

from shared_schemas.config import EnvConfig
from shared_schemas.sim import StepRequest, StepResult
from sim_server.env import ChaseEnv
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

Encoding = Literal["json", "msgpack"]

CONFIG = EnvConfig(seed=0, lost_limit=100_000)  # episodes run to the step limit


def actions(n: int) -> list[list[float]]:
    return np.random.default_rng(0).uniform(-1.0, 1.0, (n, 4)).round(4).tolist()


def in_process(steps: int, n_envs: int = 1) -> float:
    """Gymnasium ``step`` calls, round-robin over ``n_envs`` envs in this process."""
    envs = [ChaseEnv(CONFIG.model_copy(update={"seed": i})) for i in range(n_envs)]
    for env in envs:
        env.reset()
    todo = actions(steps)
    start = time.perf_counter()
    for k, a in enumerate(todo):
        env = envs[k % n_envs]
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    for env in envs:
        env.close()
    return steps / elapsed


def http_single(url: str, steps: int, encoding: Encoding = "json") -> float:
    with SimClient(url, encoding=encoding) as client:
        env_id = client.create_env(CONFIG).env_id
        client.reset(env_id)
        todo = actions(steps)
        start = time.perf_counter()
        for a in todo:
            result = client.step(env_id, a)
            if result.terminated or result.truncated:
                client.reset(env_id)
        elapsed = time.perf_counter() - start
        client.delete_env(env_id)
    return steps / elapsed


def http_single_requests(url: str, steps: int) -> float:
    """The same loop with a plain ``requests.Session`` client, for comparison."""
    with SimClient(url) as client:
        env_id = client.create_env(CONFIG).env_id
        client.reset(env_id)
    session = requests.Session()
    todo = actions(steps)
    start = time.perf_counter()
    for a in todo:
        body = StepRequest(action=a).model_dump_json()
        r = session.post(
            f"{url}/v1/envs/{env_id}/step",
            data=body,
            headers={"Content-Type": "application/json"},
            timeout=30,
        )
        result = StepResult.model_validate_json(r.content)
        if result.terminated or result.truncated:
            session.post(f"{url}/v1/envs/{env_id}/reset", timeout=30)
    elapsed = time.perf_counter() - start
    session.close()
    with SimClient(url) as client:
        client.delete_env(env_id)
    return steps / elapsed


def http_batched(url: str, batches: int, batch: int, encoding: Encoding = "json") -> float:
    with SimClient(url, encoding=encoding) as client:
        ids = [
            client.create_env(CONFIG.model_copy(update={"seed": i})).env_id for i in range(batch)
        ]
        for env_id in ids:
            client.reset(env_id)
        todo = actions(batches * batch)
        start = time.perf_counter()
        for b in range(batches):
            chunk = todo[b * batch : (b + 1) * batch]
            response = client.step_batch(dict(zip(ids, chunk, strict=True)))
            for r in response.results:
                if r.terminated or r.truncated:
                    client.reset(r.env_id)
        elapsed = time.perf_counter() - start
        for env_id in ids:
            client.delete_env(env_id)
    return batches * batch / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    batches = max(1, args.steps // args.batch)
    samples: dict[str, list[float]] = {}
    flask_only = LocalSimServer(["--step-routes", "flask"])
    with LocalSimServer() as url, flask_only as flask_url:
        http_single(url, 200)  # warm-up
        http_single(flask_url, 200)
        runs: dict[str, Callable[[], float]] = {
            "inproc": lambda: in_process(args.steps),
            "inproc_many": lambda: in_process(args.steps, args.batch),
            "single": lambda: http_single(url, args.steps),
            "single_flask": lambda: http_single(flask_url, args.steps),
            "plain": lambda: http_single_requests(url, args.steps // 2),
            "batched": lambda: http_batched(url, batches, args.batch),
            "batched_flask": lambda: http_batched(flask_url, batches, args.batch),
            "single_mp": lambda: http_single(url, args.steps, "msgpack"),
            "batched_mp": lambda: http_batched(url, batches, args.batch, "msgpack"),
        }
        for _ in range(args.rounds):
            for name, run in runs.items():
                samples.setdefault(name, []).append(run())
    m = {name: statistics.median(values) for name, values in samples.items()}

    def paired(fn: Callable[[float, float], float], of: str, against: str) -> list[float]:
        """One value per round, from that round's two measurements (same machine state)."""
        return [fn(a, b) for a, b in zip(samples[of], samples[against], strict=True)]

    def ratio(a: float, b: float) -> float:
        return a / b

    def overhead_ms(http: float, inproc: float) -> float:
        return (1.0 / http - 1.0 / inproc) * 1e3

    per_round = {
        "batched_to_in_process": paired(ratio, "batched", "inproc"),
        "batched_to_in_process_many_envs": paired(ratio, "batched", "inproc_many"),
        "single_to_in_process": paired(ratio, "single", "inproc"),
        "single_step_overhead_ms": paired(overhead_ms, "single", "inproc"),
        "flask_single_step_overhead_ms": paired(overhead_ms, "single_flask", "inproc"),
        "flask_batched_to_in_process": paired(ratio, "batched_flask", "inproc"),
        "requests_client_extra_ms": paired(overhead_ms, "plain", "single"),
        "msgpack_batched_to_in_process": paired(ratio, "batched_mp", "inproc"),
        "msgpack_single_step_overhead_ms": paired(overhead_ms, "single_mp", "inproc"),
    }
    med = {name: statistics.median(values) for name, values in per_round.items()}
    print(
        json.dumps(
            {
                "machine": {
                    "cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count(),
                    "python": platform.python_version(),
                },
                "steps": args.steps,
                "rounds": args.rounds,
                "note": "steps/s are medians over rounds; ratios and overheads are medians "
                "of each round's own ratio (in process and HTTP measured minutes apart "
                "would mix machine speeds)",
                "in_process_steps_per_s": round(m["inproc"], 1),
                "in_process_many_envs_steps_per_s": round(m["inproc_many"], 1),
                "http_single_steps_per_s": round(m["single"], 1),
                "http_single_requests_client_steps_per_s": round(m["plain"], 1),
                "http_batched_steps_per_s": round(m["batched"], 1),
                "batch_size": args.batch,
                "ratio_batched_to_in_process": round(med["batched_to_in_process"], 3),
                "ratio_batched_to_in_process_many_envs": round(
                    med["batched_to_in_process_many_envs"], 3
                ),
                "ratio_single_to_in_process": round(med["single_to_in_process"], 3),
                "single_step_http_overhead_ms": round(med["single_step_overhead_ms"], 3),
                "step_routes_through_flask": {
                    "note": "the same over a server started with --step-routes flask",
                    "http_single_steps_per_s": round(m["single_flask"], 1),
                    "single_step_http_overhead_ms": round(med["flask_single_step_overhead_ms"], 3),
                    "http_batched_steps_per_s": round(m["batched_flask"], 1),
                    "ratio_batched_to_in_process": round(med["flask_batched_to_in_process"], 3),
                },
                "requests_client_extra_ms": round(med["requests_client_extra_ms"], 3),
                "msgpack_http_single_steps_per_s": round(m["single_mp"], 1),
                "msgpack_http_batched_steps_per_s": round(m["batched_mp"], 1),
                "msgpack_ratio_batched_to_in_process": round(
                    med["msgpack_batched_to_in_process"], 3
                ),
                "msgpack_single_step_http_overhead_ms": round(
                    med["msgpack_single_step_overhead_ms"], 3
                ),
                "by_round": {k: [round(v, 3) for v in vs] for k, vs in per_round.items()},
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
