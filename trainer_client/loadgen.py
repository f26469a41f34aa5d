"""A bounded pool of client processes driving one sim server or detector service.

For ``bench/load.py`` (8 sim clients, 4 detector clients, 60 s) and its 10-second
variant in the tests. Each client is its own process with its own keep-alive
connection and its own env, as separate trainers would be: threads in one process
would share a GIL and measure the client, not the server. Every client starts at
the same instant (after its env is made), stops at the same deadline, and is capped
in requests too, so a run always ends by itself; errors are counted, never raised,
and a few are kept to say what they were.
"""

from __future__ import annotations

import multiprocessing
import time
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Barrier
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from shared_schemas.config import EnvConfig

MAX_REQUESTS_PER_S = 20_000
"""Per client: a cap far above any real rate, so a loop can never run unbounded."""
SETUP_TIMEOUT_S = 120.0
"""The longest every client may take to start, connect and make its env."""
KEPT_ERRORS = 5


class LoadConfig(BaseModel):
    """One load run: who, how many, how long."""

    target: Literal["sim", "detector"]
    url: str
    clients: int = Field(ge=1, le=64)
    seconds: float = Field(gt=0.0, le=600.0)
    env: EnvConfig = Field(
        EnvConfig(seed=0, lost_limit=100_000), description="sim: each client's env"
    )
    frame_width: int = Field(320, ge=16, le=1920, description="detector: raw RGB frame size")
    frame_height: int = Field(240, ge=16, le=1440)


class ClientResult(BaseModel):
    requests: int
    errors: int
    error_samples: list[str]
    latencies_ms: list[float]


class LoadResult(BaseModel):
    """Latency over every request of every client, throughput over the common window."""

    target: str
    clients: int
    seconds: float
    requests: int
    errors: int
    error_samples: list[str]
    throughput_rps: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    requests_per_client: list[int]


def _sim_client(config: LoadConfig, index: int, start: Barrier) -> ClientResult:
    from trainer_client.sim_client import SimClient

    rng = np.random.default_rng(index)
    env = config.env.model_copy(update={"seed": index})
    latencies: list[float] = []
    samples: list[str] = []
    errors = 0
    with SimClient(config.url, timeout_s=30.0) as client:
        env_id = client.create_env(env).env_id
        client.reset(env_id)
        start.wait(SETUP_TIMEOUT_S)
        deadline = time.monotonic() + config.seconds
        for _ in range(int(config.seconds * MAX_REQUESTS_PER_S)):
            if time.monotonic() >= deadline:
                break
            action = rng.uniform(-1.0, 1.0, 4).tolist()
            started = time.perf_counter()
            try:
                result = client.step(env_id, action)
                if result.terminated or result.truncated:
                    client.reset(env_id)
            except Exception as exc:  # counted and sampled: the run's verdict, not a crash
                errors += 1
                if len(samples) < KEPT_ERRORS:
                    samples.append(f"{type(exc).__name__}: {exc}")
                continue
            finally:
                latencies.append((time.perf_counter() - started) * 1e3)
        try:
            client.delete_env(env_id)
        except Exception as exc:
            errors += 1
            samples.append(f"delete: {type(exc).__name__}: {exc}")
    return ClientResult(
        requests=len(latencies), errors=errors, error_samples=samples, latencies_ms=latencies
    )


def _detector_client(config: LoadConfig, index: int, start: Barrier) -> ClientResult:
    from detector_service.client import DetectorClient

    rng = np.random.default_rng(index)
    frames = rng.integers(0, 256, (8, config.frame_height, config.frame_width, 3), np.uint8)
    latencies: list[float] = []
    samples: list[str] = []
    errors = 0
    with DetectorClient(config.url, timeout_s=30.0) as client:
        client.health()
        start.wait(SETUP_TIMEOUT_S)
        deadline = time.monotonic() + config.seconds
        for k in range(int(config.seconds * MAX_REQUESTS_PER_S)):
            if time.monotonic() >= deadline:
                break
            started = time.perf_counter()
            try:
                client.detect_response(frames[k % len(frames)])
            except Exception as exc:  # counted and sampled: the run's verdict, not a crash
                errors += 1
                if len(samples) < KEPT_ERRORS:
                    samples.append(f"{type(exc).__name__}: {exc}")
            finally:
                latencies.append((time.perf_counter() - started) * 1e3)
    return ClientResult(
        requests=len(latencies), errors=errors, error_samples=samples, latencies_ms=latencies
    )


def _client(config: LoadConfig, index: int, start: Barrier, results: Queue) -> None:
    worker = _sim_client if config.target == "sim" else _detector_client
    try:
        results.put((index, worker(config, index, start).model_dump_json()))
    except Exception as exc:  # a client that could not even start: reported, not hung
        start.abort()
        results.put((index, f"{type(exc).__name__}: {exc}"))


def run_load(config: LoadConfig) -> LoadResult:
    """Run ``config.clients`` client processes against ``config.url`` for ``config.seconds``.

    All clients start together, once every one has its connection and env (a barrier),
    so the window is the same for all of them.
    """
    # Forked: a client needs nothing the parent holds but its arguments, and starting
    # 8 interpreters from scratch would take longer than a short run itself.
    context = multiprocessing.get_context("fork")
    start = context.Barrier(config.clients)
    queue: Queue = context.Queue()
    procs = [
        context.Process(target=_client, args=(config, i, start, queue), daemon=True)
        for i in range(config.clients)
    ]
    for proc in procs:
        proc.start()
    answers: dict[int, str] = {}
    try:
        for _ in procs:
            index, answer = queue.get(timeout=SETUP_TIMEOUT_S + config.seconds + 60)
            answers[index] = answer
    finally:
        for proc in procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
    failed = [a for a in answers.values() if not a.startswith("{")]
    if failed:
        raise RuntimeError(f"load clients failed to start: {failed[:3]}")
    results = [ClientResult.model_validate_json(answers[i]) for i in range(config.clients)]
    latencies = np.concatenate([np.asarray(r.latencies_ms, dtype=float) for r in results])
    requests = int(latencies.size)
    p50, p90, p99 = np.percentile(latencies, [50, 90, 99]) if requests else (0.0, 0.0, 0.0)
    return LoadResult(
        target=config.target,
        clients=config.clients,
        seconds=config.seconds,
        requests=requests,
        errors=sum(r.errors for r in results),
        error_samples=[s for r in results for s in r.error_samples][:KEPT_ERRORS],
        throughput_rps=requests / config.seconds,
        p50_ms=float(p50),
        p90_ms=float(p90),
        p99_ms=float(p99),
        max_ms=float(latencies.max()) if requests else 0.0,
        requests_per_client=[r.requests for r in results],
    )
