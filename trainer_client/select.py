"""Pick the best policy snapshot of a run on *validation* seeds: ``python -m
trainer_client.select RUN``.

Training's last policy is not always its best (DDPG's performance wanders), so a
run's snapshots (``RUN/snapshots/policy_*.pt``, one per checkpoint) are scored by
tracking accuracy on seeded episodes of every named scenario, and the best is
copied to ``RUN/best_policy.pt``. The seeds come from ``VALIDATION_SEED``, neither
training's nor evaluation's, so choosing a snapshot does not peek at the
evaluation episodes the README reports.

Short episodes do not show a fault that takes thousands of steps to build up (the
policy shipped on 2026-12-13 lost the intruder in half of its 30 000-step endurance
runs on one CPU, and scored well on these episodes), so ``--endurance N`` also flies
N validation endurance runs per snapshot, and a snapshot that loses the intruder
for ``ENDURANCE_LOSS_LIMIT`` steps in any of them is not chosen while another kept
it in all.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

from shared_schemas.config import TRAINING_SCENARIOS, EnvConfig
from trainer_client.evaluate import ENDURANCE_STEPS, EvalConfig, resolve_scenarios, run_scenario
from trainer_client.local_server import LocalSimServer
from trainer_client.metrics import episode_metrics
from trainer_client.policy import Controller, load_policy

VALIDATION_SEED = 7_770_001
BEST_NAME = "best_policy.pt"
ENDURANCE_LOSS_LIMIT: int = EnvConfig.model_fields["lost_limit"].default
"""SPEC's endurance target: the intruder is never out of view this many steps running,
the env's T_max (``EnvConfig.lost_limit``), where an episode ends by a loss."""
ENDURANCE_LANES = 9_000
"""Lane base of the endurance runs: the named scenarios take 0, 1000, ... 7000."""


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


def endurance_losses(
    urls: list[str], controller: Controller, runs: int, seed: int, steps: int = ENDURANCE_STEPS
) -> list[int]:
    """The longest lost streak of each of ``runs`` endurance episodes (varying speed,
    ``steps`` long), flown at once; an episode ended by a loss counts its rest as lost."""
    config = EvalConfig(sims=urls, scenarios=["endurance"])
    scenario = resolve_scenarios(config)[0]
    env = scenario.env.model_copy(update={"max_steps": steps})
    scenario = dataclasses.replace(scenario, env=env, episodes=runs)
    traces = run_scenario(urls, scenario, ENDURANCE_LANES, [controller], seed)
    return [episode_metrics(trace).longest_lost_streak for trace in traces[controller.name]]


def choose(points: list[dict[str, Any]]) -> dict[str, Any]:
    """The most accurate point (the later on a tie) among those that kept the intruder
    in every endurance run they flew; among all of them where none did."""
    kept = [p for p in points if p.get("endurance_longest_loss", 0) < ENDURANCE_LOSS_LIMIT]
    return max(kept or points, key=lambda p: (p["accuracy"], p["steps"]))


def snapshots(run: Path, every: int) -> list[Path]:
    """Every ``every``-th snapshot of the run, and always its last."""
    found = sorted((run / "snapshots").glob("policy_*.pt"))
    chosen = found[every - 1 :: every]
    if found and found[-1] not in chosen:
        chosen.append(found[-1])
    return chosen


def curve(
    urls: list[str], paths: list[Path], episodes: int, seed: int, endurance: int = 0
) -> list[dict[str, Any]]:
    points = []
    for path in paths:
        policy = load_policy(str(path))
        trained = policy.meta["trained"]
        accuracy = tracking_accuracy(urls, policy, episodes, seed)
        point = {
            "snapshot": path.name,
            "steps": trained["steps"],
            "wall_s": trained["wall_s"],
            "accuracy": round(accuracy, 4),
        }
        if endurance:
            losses = endurance_losses(urls, policy, endurance, seed)
            point |= {"endurance_losses": losses, "endurance_longest_loss": max(losses)}
        points.append(point)
    return points


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path)
    parser.add_argument("--every", type=int, default=4, help="score every n-th snapshot")
    parser.add_argument("--episodes", type=int, default=3, help="per named scenario")
    parser.add_argument(
        "--endurance",
        type=int,
        default=0,
        help=f"endurance runs ({ENDURANCE_STEPS} steps) per snapshot; one that loses the intruder "
        f"for {ENDURANCE_LOSS_LIMIT} steps is not chosen while another kept it",
    )
    args = parser.parse_args()
    for name, least in (("every", 1), ("episodes", 1), ("endurance", 0)):
        if getattr(args, name) < least:
            parser.error(f"--{name} must be at least {least}, got {getattr(args, name)}")
    paths = snapshots(args.run, args.every)
    if not paths:
        raise SystemExit(f"{args.run} has no snapshots/policy_*.pt")
    with LocalSimServer() as a, LocalSimServer() as b:
        points = curve([a, b], paths, args.episodes, VALIDATION_SEED, args.endurance)
    best = choose(points)
    shutil.copyfile(args.run / "snapshots" / best["snapshot"], args.run / BEST_NAME)
    result = {
        "validation_seed": VALIDATION_SEED,
        "endurance_runs": args.endurance,
        "curve": points,
        "best": best,
    }
    (args.run / "selection.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
