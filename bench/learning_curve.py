"""Tracking accuracy against training wall clock: evaluates a run's policy snapshots.

Every ``--every``-th snapshot in ``RUN/snapshots/`` (and the last) flies seeded
episodes of each named scenario on the *evaluation* seeds (the same episodes for
every snapshot, and for the PID as the reference). Prints JSON: per snapshot the
transitions, the training wall clock when it was saved, and the tracking accuracy.

Usage: ``python bench/learning_curve.py runs/shipped [--every 4] [--episodes 1]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from trainer_client.evaluate import EVAL_SEED, EvalConfig, load_controller
from trainer_client.local_server import LocalSimServer
from trainer_client.select import curve, snapshots, tracking_accuracy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path)
    parser.add_argument("--every", type=int, default=4, help="every n-th snapshot")
    parser.add_argument("--episodes", type=int, default=1, help="per named scenario")
    args = parser.parse_args()
    result: dict[str, Any] = {"run": str(args.run), "episodes_per_scenario": args.episodes}
    with LocalSimServer() as a, LocalSimServer() as b:
        urls = [a, b]
        pid = load_controller("pid", EvalConfig(sims=urls).env)
        result["pid_accuracy"] = round(tracking_accuracy(urls, pid, args.episodes, EVAL_SEED), 4)
        paths = snapshots(args.run, args.every)
        result["curve"] = curve(urls, paths, args.episodes, EVAL_SEED)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
