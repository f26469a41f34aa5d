"""Pick the best policy snapshot of a run on *validation* seeds: ``python -m
trainer_client.select RUN``.

Training's last policy is not always its best (DDPG's performance wanders), so a
run's snapshots (``RUN/snapshots/policy_*.pt``, one per checkpoint) are scored by
tracking accuracy on seeded episodes of every named scenario, and the best is
copied to ``RUN/best_policy.pt``. The seeds come from ``VALIDATION_SEED``, neither
training's nor evaluation's, so choosing a snapshot does not peek at the
evaluation episodes the README reports.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

from shared_schemas.config import TRAINING_SCENARIOS
from trainer_client.evaluate import EvalConfig, resolve_scenarios, run_scenario
from trainer_client.local_server import LocalSimServer
from trainer_client.metrics import episode_metrics
from trainer_client.policy import Controller, load_policy

VALIDATION_SEED = 7_770_001
BEST_NAME = "best_policy.pt"


def tracking_accuracy(urls: list[str], controller: Controller, episodes: int, seed: int) -> float:
    """TTT over planned steps, over ``episodes`` episodes of each named scenario."""
    names = [s.value for s in TRAINING_SCENARIOS]
    config = EvalConfig(sims=urls, scenarios=names, episodes=episodes)
    tracked = planned = 0
    for index, scenario in enumerate(resolve_scenarios(config)):
        traces = run_scenario(urls, scenario, index * 1000, [controller], seed)
        for trace in traces[controller.name]:
            m = episode_metrics(trace)
            tracked, planned = tracked + m.ttt, planned + m.planned_steps
    return tracked / max(1, planned)


def snapshots(run: Path, every: int) -> list[Path]:
    """Every ``every``-th snapshot of the run, and always its last."""
    found = sorted((run / "snapshots").glob("policy_*.pt"))
    chosen = found[every - 1 :: every]
    if found and found[-1] not in chosen:
        chosen.append(found[-1])
    return chosen


def curve(urls: list[str], paths: list[Path], episodes: int, seed: int) -> list[dict[str, Any]]:
    points = []
    for path in paths:
        policy = load_policy(str(path))
        trained = policy.meta["trained"]
        accuracy = tracking_accuracy(urls, policy, episodes, seed)
        points.append(
            {
                "snapshot": path.name,
                "steps": trained["steps"],
                "wall_s": trained["wall_s"],
                "accuracy": round(accuracy, 4),
            }
        )
    return points


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path)
    parser.add_argument("--every", type=int, default=4, help="score every n-th snapshot")
    parser.add_argument("--episodes", type=int, default=3, help="per named scenario")
    args = parser.parse_args()
    paths = snapshots(args.run, args.every)
    if not paths:
        raise SystemExit(f"{args.run} has no snapshots/policy_*.pt")
    with LocalSimServer() as a, LocalSimServer() as b:
        points = curve([a, b], paths, args.episodes, VALIDATION_SEED)
    best = max(points, key=lambda p: (p["accuracy"], p["steps"]))
    shutil.copyfile(args.run / "snapshots" / best["snapshot"], args.run / BEST_NAME)
    result = {"validation_seed": VALIDATION_SEED, "curve": points, "best": best}
    (args.run / "selection.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
