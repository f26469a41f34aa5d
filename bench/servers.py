"""The same sim app under different WSGI servers, side by side in one run.

Why: the hot path's floor is the server, not the app (``bench/hot_path.py``).
Each server here runs the unchanged ``sim_server.app.create_app()`` in one process
with 8 threads (envs live in that process's memory), on loopback, and the project's
own ``SimClient`` drives it over one kept-alive connection: granian as ``chaser sim
serve`` runs it, and the two a user would otherwise pick, gunicorn's gthread worker
(what this project used before) and waitress. Rounds alternate between the servers so
drifting machine load hits them alike; the figures are medians of the rounds, in
microseconds per request, with each server's ratio to granian.

The alternatives come with the ``peers`` extra (``pip install -e '.[peers]'``); a
server that is not installed is skipped and named in ``skipped``.

    python bench/servers.py [--rounds 5] [--calls 600]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack

import numpy as np

from shared_schemas.config import EnvConfig
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

CONFIG = EnvConfig(seed=0, lost_limit=100_000, max_steps=1_000_000)
BATCH = 16
THREADS = 8

PORT = "{port}"
"""Stands for the free port in a server's command line."""
WAITRESS = [
    "-c",
    "import sys, waitress; from sim_server.app import create_app; "
    f"waitress.serve(create_app(), host='127.0.0.1', port=int(sys.argv[1]), threads={THREADS})",
    PORT,
]
GUNICORN = [
    "-m",
    "gunicorn",
    "--worker-class",
    "gthread",
    "--workers",
    "1",
    "--threads",
    str(THREADS),
    "--keep-alive",
    "75",
    "--bind",
    f"127.0.0.1:{PORT}",
    "sim_server.app:create_app()",
]


class ArgvServer(LocalSimServer):
    """The sim app under another server: ``python ARGS``, this server's free port put in
    for ``{port}``; started, health-checked and stopped as the project's own is."""

    def __init__(self, args: list[str]) -> None:
        super().__init__()
        self.args = args

    def command(self) -> list[str]:
        return [sys.executable, *(a.replace(PORT, str(self.port)) for a in self.args)]


class Driver:
    """One client with one env and a batch of envs on one server."""

    def __init__(self, url: str) -> None:
        self.client = SimClient(url)
        self.rng = np.random.default_rng(0)
        self.single = self.client.create_env(CONFIG).env_id
        self.client.reset(self.single)
        self.batch = [
            self.client.create_env(CONFIG.model_copy(update={"seed": i})).env_id
            for i in range(BATCH)
        ]
        for env_id in self.batch:
            self.client.reset(env_id)

    def calls(self) -> dict[str, Callable[[], object]]:
        return {
            "healthz": lambda: self.client.request("GET", "/healthz"),
            "step": lambda: self.client.step(self.single, self.rng.uniform(-1, 1, 4).tolist()),
            "batch16": lambda: self.client.step_batch(
                {i: self.rng.uniform(-1, 1, 4).tolist() for i in self.batch}
            ),
        }


def per_call_us(fn: Callable[[], object], calls: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--calls", type=int, default=600, help="single calls per round")
    args = parser.parse_args()
    candidates: dict[str, list[str] | None] = {
        "granian": None,
        "gunicorn_gthread": GUNICORN,
        "waitress": WAITRESS,
    }
    skipped = [name for name in candidates if name != "granian" and not _has(name.split("_")[0])]
    counts = {"healthz": args.calls, "step": args.calls, "batch16": max(1, args.calls // BATCH)}
    samples: dict[str, dict[str, list[float]]] = {}
    with ExitStack() as stack:
        drivers: dict[str, Driver] = {}
        for name, argv in candidates.items():
            if name in skipped:
                continue
            server = LocalSimServer() if argv is None else ArgvServer(argv)
            drivers[name] = Driver(stack.enter_context(server))
            stack.callback(drivers[name].client.close)
        for _ in range(args.rounds):
            for name, driver in drivers.items():
                for what, fn in driver.calls().items():
                    us = per_call_us(fn, counts[what])
                    samples.setdefault(name, {}).setdefault(what, []).append(us)
    medians = {
        name: {what: round(statistics.median(v), 1) for what, v in by_what.items()}
        for name, by_what in samples.items()
    }
    base = medians["granian"]
    print(
        json.dumps(
            {
                "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
                f"load {os.getloadavg()[0]:.2f}",
                "python": platform.python_version(),
                "rounds": args.rounds,
                "us_per_request": medians,
                "ratio_to_granian": {
                    name: {what: round(us / base[what], 3) for what, us in m.items()}
                    for name, m in medians.items()
                },
                "skipped": skipped,
            },
            indent=2,
        )
    )


def _has(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


if __name__ == "__main__":
    main()
