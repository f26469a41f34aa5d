"""Where a training step's time goes over HTTP: client, wire, server, env, in one run.

For one step (``POST /v1/envs/{id}/step``) and one batch of 16 (``POST /v1/step``),
as a trainer makes them over a kept-alive loopback connection, in JSON and in
MessagePack:

* ``round_trip``: what the client waits, from building the request to the parsed answer;
* ``server_handler``: the sim's own time for the request (its ``/metrics`` histogram:
  Flask dispatch, body parsing, env steps, serialising the answer);
* ``env``: the same steps taken in this process (``ChaseEnv.step_wire``);
* ``client_codec``: building the request and parsing the answer, in this process;
* ``wire_and_framework`` = round trip - handler - client codec: the socket both ways,
  the HTTP server, werkzeug, and the processes taking turns on the cores;
* ``floor``: the round trip of ``GET /healthz``, the least a request costs.

Microseconds, medians of several repeats; one JSON object. Ratios matter more than
absolutes on this noisy machine.

    python bench/hot_path.py [--steps 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import time
from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from shared_schemas.config import EnvConfig
from shared_schemas.encoding import pack, validate
from shared_schemas.sim import (
    BatchStepItem,
    BatchStepRequest,
    BatchStepResponse,
    BatchStepResult,
    StepRequest,
    StepResult,
)
from sim_server.env import ChaseEnv
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

CONFIG = EnvConfig(seed=0, lost_limit=100_000, max_steps=1_000_000)
BATCH = 16
REPEATS = 5
Encoding = Literal["json", "msgpack"]
MEDIA = {"json": "application/json", "msgpack": "application/msgpack"}


def per_call_us(fn: Callable[[], object], calls: int) -> float:
    fn()
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(times)


def handler_us(client: SimClient, route: str) -> tuple[float, float]:
    """(sum of seconds, count) of the server's latency histogram for ``route``."""
    text = client.request("GET", "/metrics")[2].decode()
    found = []
    for kind in ("sum", "count"):
        pattern = rf'chaser_sim_request_seconds_{kind}{{route="{re.escape(route)}"}} (\S+)'
        match = re.search(pattern, text)
        found.append(float(match.group(1)) if match else 0.0)
    return found[0], found[1]


def codec_us(encoding: Encoding, batch: int) -> float:
    """Building one request and parsing its answer, as the client does."""
    env = ChaseEnv(CONFIG)
    env.reset()
    result = env.step_wire([0.1, 0.0, 0.0, 0.0])
    env.close()
    action = [0.1, 0.0, 0.0, 0.0]
    media = MEDIA[encoding]
    if batch == 1:
        answer = pack(result) if encoding == "msgpack" else result.model_dump_json().encode()

        def one() -> None:
            body = StepRequest(action=action)
            _ = pack(body) if encoding == "msgpack" else body.model_dump_json().encode()
            validate(StepResult, answer, media)

        return per_call_us(one, 2000)
    rows = [
        BatchStepResult.model_construct(env_id=f"{i:016x}", **dict(result)) for i in range(batch)
    ]
    response = BatchStepResponse.model_construct(results=rows)
    answer = pack(response) if encoding == "msgpack" else response.model_dump_json().encode()

    def many() -> None:
        body = BatchStepRequest(
            items=[BatchStepItem(env_id=f"{i:016x}", action=action) for i in range(batch)]
        )
        _ = pack(body) if encoding == "msgpack" else body.model_dump_json().encode()
        validate(BatchStepResponse, answer, media)

    return per_call_us(many, 200)


def env_us(steps: int, batch: int) -> float:
    """``batch`` envs stepped once each, in this process: what the server's handler runs."""
    envs = [ChaseEnv(CONFIG.model_copy(update={"seed": i})) for i in range(batch)]
    for env in envs:
        env.reset()
    rng = np.random.default_rng(0)

    def step_all() -> None:
        for env in envs:
            env.step_wire(rng.uniform(-1.0, 1.0, 4).tolist())

    us = per_call_us(step_all, max(1, steps // batch))
    for env in envs:
        env.close()
    return us


def over_http(url: str, steps: int, batch: int, encoding: Encoding) -> dict[str, float]:
    rng = np.random.default_rng(0)
    with SimClient(url, encoding=encoding) as client:
        ids = [
            client.create_env(CONFIG.model_copy(update={"seed": i})).env_id for i in range(batch)
        ]
        for env_id in ids:
            client.reset(env_id)
        route = "/v1/envs/<env_id>/step" if batch == 1 else "/v1/step"

        def call() -> None:
            if batch == 1:
                client.step(ids[0], rng.uniform(-1.0, 1.0, 4).tolist())
            else:
                client.step_batch({i: rng.uniform(-1.0, 1.0, 4).tolist() for i in ids})

        call()
        before = handler_us(client, route)
        calls = max(1, steps // batch)
        round_trip = per_call_us(call, calls)
        after = handler_us(client, route)
        floor = per_call_us(lambda: client.request("GET", "/healthz"), 500)
        for env_id in ids:
            client.delete_env(env_id)
    handler = (after[0] - before[0]) / max(1.0, after[1] - before[1]) * 1e6
    return {"round_trip": round_trip, "server_handler": handler, "floor": floor}


def breakdown(url: str, steps: int, batch: int, encoding: Encoding, env: float) -> dict[str, Any]:
    http = over_http(url, steps, batch, encoding)
    codec = codec_us(encoding, batch)
    row = {
        **http,
        "env": env,
        "client_codec": codec,
        "server_beyond_env": http["server_handler"] - env,
        "wire_and_framework": http["round_trip"] - http["server_handler"] - codec,
        "overhead_vs_in_process": http["round_trip"] - env,
        "per_step_round_trip": http["round_trip"] / batch,
        "ratio_to_in_process": env / http["round_trip"],
    }
    return {k: round(v, 1 if k != "ratio_to_in_process" else 3) for k, v in row.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    env_single, env_batch = env_us(args.steps, 1), env_us(args.steps, BATCH)
    report: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "units": "microseconds per request (per step where named)",
    }
    with LocalSimServer() as url:
        for encoding in ("json", "msgpack"):
            report[f"single_{encoding}"] = breakdown(url, args.steps, 1, encoding, env_single)
            report[f"batch{BATCH}_{encoding}"] = breakdown(
                url, args.steps, BATCH, encoding, env_batch
            )
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
