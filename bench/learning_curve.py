"""Tracking accuracy against training wall clock: evaluates a run's policy snapshots.

Every ``--every``-th snapshot in ``RUN/snapshots/`` flies one seeded episode of each
named scenario (the same episodes for every snapshot, and for the PID as the
reference), and the JSON gives, per snapshot, the transitions, the wall clock of
training when it was saved, and the tracking accuracy over all those episodes.

Usage: ``python bench/learning_curve.py runs/shipped [--every 4] [--episodes 1]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from shared_schemas.config import TRAINING_SCENARIOS
from trainer_client.evaluate import (
    EVAL_SEED,
    EvalConfig,
    load_controller,
    resolve_scenarios,
    run_scenario,
)
from trainer_client.local_server import LocalSimServer
from trainer_client.metrics import episode_metrics
from trainer_client.policy import Controller, load_policy


def accuracy(urls: list[str], controller: Controller, episodes: int) -> float:
    names = [s.value for s in TRAINING_SCENARIOS]
    config = EvalConfig(sims=urls, scenarios=names, episodes=episodes)
    tracked = planned = 0
    for index, scenario in enumerate(resolve_scenarios(config)):
        traces = run_scenario(urls, scenario, index * 1000, [controller], EVAL_SEED)
        for trace in traces[controller.name]:
            m = episode_metrics(trace)
            tracked, planned = tracked + m.ttt, planned + m.planned_steps
    return tracked / max(1, planned)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path)
    parser.add_argument("--every", type=int, default=4, help="every n-th snapshot")
    parser.add_argument("--episodes", type=int, default=1, help="per named scenario")
    args = parser.parse_args()
    snapshots = sorted((args.run / "snapshots").glob("policy_*.pt"))
    chosen = snapshots[args.every - 1 :: args.every]
    if snapshots and snapshots[-1] not in chosen:
        chosen.append(snapshots[-1])
    result: dict[str, Any] = {"run": str(args.run), "episodes_per_scenario": args.episodes}
    with LocalSimServer() as a, LocalSimServer() as b:
        urls = [a, b]
        pid = load_controller("pid", EvalConfig(sims=urls).env)
        result["pid_accuracy"] = round(accuracy(urls, pid, args.episodes), 4)
        curve = []
        for path in chosen:
            policy = load_policy(str(path))
            trained = policy.meta["trained"]
            curve.append(
                {
                    "steps": trained["steps"],
                    "wall_s": trained["wall_s"],
                    "accuracy": round(accuracy(urls, policy, args.episodes), 4),
                }
            )
        result["curve"] = curve
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
