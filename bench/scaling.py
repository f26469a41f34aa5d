"""Scaling out sim workers: aggregate env steps/s with 1, 2 and 4 sim servers.

Prints one JSON object. Each sim server is its own server process on loopback
(as each would be its own container or host); one driver drives them all through
``RemoteVectorEnv``, exactly as ``chaser train`` does (one POST /v1/step per server
per step, all servers at once), with seeded random actions and no learning, so the
figure is what the sims can deliver, not what DDPG consumes. Two observation modes:

* ``oracle``: the hull projected into the camera (physics + JSON only);
* ``vision``: the sim renders each frame and asks a detector service for the box
  (``observation_mode: detector``, one detector process shared by all sims).

For each mode the servers run side by side in one run and the ratio to one server
is the figure to compare (these machines are noisy). Beside the rates, the CPU time
each part spent per env step (the sim servers, the driver, the detector; read from
``/proc``) is printed: it changes less than a rate when other work shares the
cores, and ``projection`` turns it into the rates and ratios an idle machine with
``--cores`` cores would give (see ``projection``). A sim server uses about one core
(PyBullet holds the GIL), so the ceiling is the number of cores: on 2 cores, 4
servers cannot beat 2 by much, and the driver and the detector take their share.

    python bench/scaling.py [--servers 1,2,4] [--modes oracle,vision] [--seconds 8]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from detector_service.local_server import LocalDetectorServer
from detector_service.settings import DEFAULT_WEIGHTS
from shared_schemas.config import EnvConfig
from trainer_client.local_server import LocalSimServer
from trainer_client.vector_env import RemoteVectorEnv

TARGET_2_SERVERS = 1.7
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def process_tree(root: int) -> list[int]:
    """``root`` and every process below it (a server's main process and its worker)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found


def cpu_seconds(roots: list[int]) -> float:
    """User + system CPU time of the processes under ``roots`` so far."""
    total = 0
    for root in roots:
        for pid in process_tree(root):
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / CLOCK_TICKS


def env_config(mode: str, width: int, height: int) -> EnvConfig:
    fields: dict[str, Any] = {
        "camera": {"width": width, "height": height},
        "lost_limit": 100_000,  # episodes run to the step limit: resets stay rare
    }
    if mode == "vision":
        fields["observation_mode"] = "detector"
    return EnvConfig.model_validate(fields)


@contextlib.contextmanager
def detector(weights: Path | None) -> Iterator[LocalDetectorServer]:
    """A detector service with ``weights``, the shipped ones, or a fresh seeded model."""
    if weights is None and DEFAULT_WEIGHTS.exists():
        weights = DEFAULT_WEIGHTS
    with tempfile.TemporaryDirectory() as tmp:
        if weights is None:
            import torch

            from detector_service.model import CenterNet, save_weights

            torch.manual_seed(0)
            weights = Path(tmp) / "fresh.pt"
            save_weights(weights, CenterNet())
        server = LocalDetectorServer(weights)
        server.start()
        try:
            yield server
        finally:
            server.stop()


def measure(
    servers: list[LocalSimServer],
    config: EnvConfig,
    envs_per_server: int,
    seconds: float,
    warmup_s: float,
    detector_pid: int | None,
) -> dict[str, Any]:
    """Aggregate env steps/s over ``seconds`` of stepping every env of every server."""
    urls = [s.url for s in servers]
    sim_pids = [s.process.pid for s in servers if s.process is not None]
    num_envs = envs_per_server * len(urls)
    vec = RemoteVectorEnv(urls, num_envs, config, seed=0)
    try:
        rng = np.random.default_rng(0)
        vec.reset()
        steps, start = 0, time.perf_counter()
        measuring = False
        cpu0 = (0.0, 0.0, 0.0)
        while True:
            vec.step(rng.uniform(-1.0, 1.0, (num_envs, 4)))
            now = time.perf_counter()
            if not measuring and now - start >= warmup_s:
                measuring, steps, start = True, 0, now
                cpu0 = cpu_now(sim_pids, detector_pid)
                continue
            steps += num_envs
            if measuring and now - start >= seconds:
                break
        elapsed = time.perf_counter() - start
        cpu1 = cpu_now(sim_pids, detector_pid)
    finally:
        vec.close()
    spent = [1e6 * (b - a) / steps for a, b in zip(cpu0, cpu1, strict=True)]
    sims_us, driver_us, detector_us = spent
    return {
        "servers": len(urls),
        "envs": num_envs,
        "env_steps_per_s": round(steps / elapsed, 1),
        "seconds": round(elapsed, 2),
        "cpu_us_per_env_step": {
            "sim_servers": round(sims_us, 1),
            "driver": round(driver_us, 1),
            "detector": round(detector_us, 1),
        },
        "sim_events": [str(e) for e in vec.events],
    }


def cpu_now(sim_pids: list[int], detector_pid: int | None) -> tuple[float, float, float]:
    detector = cpu_seconds([detector_pid]) if detector_pid is not None else 0.0
    return cpu_seconds(sim_pids), time.process_time(), detector


def projection(runs: list[dict[str, Any]], cores: int) -> dict[str, Any]:
    """Rates an idle machine with ``cores`` cores would give, from the CPU per step.

    The driver steps in lockstep: it builds and parses every server's batch (one
    Python process: serial, ``c`` per env step), while the servers step their own envs
    in parallel (``s`` per env step, plus ``d`` waiting for the detector in vision
    mode). One vector step of ``E`` envs on ``n`` servers takes ``E*c + (E/n)*(s+d)``,
    and never less than ``E*(c+s+d)/cores`` (all the work shared over the cores).
    """
    rates = {}
    for run in runs:
        n, cost = run["servers"], run["cpu_us_per_env_step"]
        envs = run["envs"]
        c, s, d = cost["driver"], cost["sim_servers"], cost["detector"]
        lockstep = envs * c + envs / n * (s + d)
        cpu_bound = envs * (c + s + d) / cores
        wall_us = max(lockstep, cpu_bound)
        rates[n] = envs * 1e6 / wall_us if wall_us else 0.0
    base = rates.get(1) or 0.0
    return {
        "cores": cores,
        "model": "lockstep driver, parallel servers, bounded by cores",
        "env_steps_per_s": {str(n): round(r, 1) for n, r in rates.items()},
        "ratio_to_1": {str(n): round(r / base, 2) if base else None for n, r in rates.items()},
    }


def run_mode(
    mode: str,
    counts: list[int],
    args: argparse.Namespace,
    detector_url: str | None,
    detector_pid: int | None,
) -> dict[str, Any]:
    config = env_config(mode, args.width, args.height)
    if detector_url is not None:
        config = config.model_copy(
            update={"detector": config.detector.model_copy(update={"url": detector_url})}
        )
    rows = []
    with contextlib.ExitStack() as stack:
        servers = [LocalSimServer() for _ in range(max(counts))]
        for server in servers:
            server.start()
            stack.callback(server.stop)
        for n in counts:
            rows.append(
                measure(servers[:n], config, args.envs_per_server, args.seconds, 1.0, detector_pid)
            )
    base = rows[0]["env_steps_per_s"]
    for row in rows:
        row["ratio_to_1"] = round(row["env_steps_per_s"] / base, 2) if base else None
    return {
        "config": {"camera": f"{args.width}x{args.height}", "mode": mode},
        "runs": rows,
        "projection": projection(rows, args.cores),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--servers", default="1,2,4", help="sim server counts to compare")
    parser.add_argument("--modes", default="oracle,vision")
    parser.add_argument("--envs-per-server", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=8.0, help="measured time per point")
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--weights", type=Path, help="detector weights (default: shipped)")
    parser.add_argument(
        "--cores", type=int, default=2, help="cores of the idle machine to project onto"
    )
    args = parser.parse_args()
    counts = sorted({int(x) for x in args.servers.split(",")})
    if counts[0] != 1:
        counts = [1, *counts]
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    load_before = os.getloadavg()
    results: dict[str, Any] = {}
    for mode in modes:
        if mode == "vision":
            with detector(args.weights) as det:
                pid = det.process.pid if det.process is not None else None
                results[mode] = run_mode(mode, counts, args, det.url, pid)
        else:
            results[mode] = run_mode(mode, counts, args, None, None)
    two = {
        m: next((r["ratio_to_1"] for r in results[m]["runs"] if r["servers"] == 2), None)
        for m in results
    }
    print(
        json.dumps(
            {
                "bench": "scaling",
                "machine": {
                    "cpus": os.cpu_count(),
                    "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version(),
                    "load_average_before": [round(x, 2) for x in load_before],
                    "load_average_after": [round(x, 2) for x in os.getloadavg()],
                },
                "driver": "one RemoteVectorEnv (as chaser train), random actions, no learning",
                "envs_per_server": args.envs_per_server,
                "results": results,
                "target_ratio_2_servers": TARGET_2_SERVERS,
                "ratio_2_servers": two,
                "projected_ratio_2_servers": {
                    m: results[m]["projection"]["ratio_to_1"].get("2") for m in results
                },
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
