"""Load, side by side in one run: one sim server under 8 clients, one detector under 4.

Each client is its own process with its own env and keep-alive connection
(``trainer_client.loadgen``); all start together and stop at the same deadline.
Beside each loaded run, the same server under one client for a shorter window, so
the JSON says how throughput scales and what latency the load costs (ratios are the
figures to compare: this machine is noisy). Sim: default env (oracle observations),
random actions, one step per request (a reset at an episode's end is inside that
request's latency). Detector: 320x240 raw RGB frames to ``POST /v1/detect``, the
shipped weights if present, else a freshly initialised model (the same computation).

    python bench/load.py [--seconds 60] [--baseline-seconds 10] [--sim-clients 8]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

import torch

from detector_service.local_server import LocalDetectorServer
from detector_service.model import CenterNet, save_weights
from detector_service.settings import DEFAULT_WEIGHTS
from trainer_client.loadgen import LoadConfig, LoadResult, run_load
from trainer_client.local_server import LocalSimServer


def pair(target: str, url: str, clients: int, seconds: float, baseline_s: float) -> dict[str, Any]:
    """One client for ``baseline_s``, then ``clients`` for ``seconds``, on one server."""
    one = run_load(LoadConfig(target=target, url=url, clients=1, seconds=baseline_s))
    many = run_load(LoadConfig(target=target, url=url, clients=clients, seconds=seconds))
    return {
        "one_client": _row(one),
        "loaded": _row(many),
        "throughput_ratio": round(many.throughput_rps / one.throughput_rps, 2),
        "p50_ratio": round(many.p50_ms / one.p50_ms, 2),
    }


def _row(result: LoadResult) -> dict[str, Any]:
    row = result.model_dump()
    for key in ("throughput_rps", "p50_ms", "p90_ms", "p99_ms", "max_ms"):
        row[key] = round(row[key], 2)
    return row


def detector_weights(scratch: Path) -> tuple[Path, str]:
    if DEFAULT_WEIGHTS.exists():
        return DEFAULT_WEIGHTS, "shipped"
    torch.manual_seed(0)
    path = scratch / "fresh.pt"
    save_weights(path, CenterNet())
    return path, "fresh (untrained, same network and cost)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--baseline-seconds", type=float, default=10.0)
    parser.add_argument("--sim-clients", type=int, default=8)
    parser.add_argument("--detector-clients", type=int, default=4)
    args = parser.parse_args()
    report: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "seconds": args.seconds,
    }
    with LocalSimServer() as url:
        report["sim"] = pair("sim", url, args.sim_clients, args.seconds, args.baseline_seconds)
    with tempfile.TemporaryDirectory() as scratch:
        weights, kind = detector_weights(Path(scratch))
        with LocalDetectorServer(weights) as url:
            report["detector"] = pair(
                "detector", url, args.detector_clients, args.seconds, args.baseline_seconds
            )
            report["detector"]["weights"] = kind
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
