"""Tuning the PID baseline honestly: a coordinate search on held-out tuning seeds.

The procedure, all of it reproducible from the command line:

1. **Objective.** Mean tracking accuracy: for every episode, the steps with
   ``info["visible"]`` divided by the *planned* ``max_steps`` (an episode that ends
   early because the intruder was lost for ``lost_limit`` steps counts its
   remaining steps as not tracked), averaged over all episodes. Ties break toward
   the earlier candidate, so a change must strictly help to be kept.
2. **Episodes.** In-process ``ChaseEnv``s, ``episodes`` per training scenario
   (``TRAINING_SCENARIOS``), all candidates meeting the *same* intruders (common
   random numbers: a fair comparison between candidates).
3. **Seeds.** Tuning seeds come from ``np.random.SeedSequence(TUNING_ENTROPY)``
   with ``TUNING_ENTROPY = 424242``, an entropy no evaluation or training run uses
   (those derive their seeds from their own base seeds), so the gains are not fitted
   to the episodes they are later judged on. The report lists the seeds.
4. **Search.** Start from hand-set gains; for each tuned parameter in turn try it
   scaled up by ``step``, then down (a zero parameter tries its first value from
   ``TUNED`` instead; each stays in its ``TUNED`` range), and keep the first trial
   that beats the incumbent. A pass with no improvement halves the
   log-step (``step -> sqrt(step)``). Stops after ``budget`` candidate evaluations.
5. **Not tuned.** The following distance (``target_distance_m``): visibility alone
   rewards hanging far back, which is no baseline for a policy rewarded for a large
   box; it stays at the hand-set 10 m.

``python -m trainer_client.pid_tuning --out runs/pid_tuning`` writes
``pid_tuning.json``: the tuned ``PIDConfig``, the score history and per-scenario
accuracies of the start and the result.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from shared_schemas.config import TRAINING_SCENARIOS, EnvConfig, ScenarioName
from sim_server.env import ChaseEnv
from trainer_client.pid import PIDConfig, PIDController

TUNING_ENTROPY = 424242
"""Entropy of the tuning seeds; nothing else in the project seeds from it."""

TUNED: dict[str, tuple[float, float, float]] = {
    # name: (lowest, highest, value tried first when the parameter is 0)
    "yaw.kp": (0.0, 10.0, 1.0),
    "yaw.ki": (0.0, 5.0, 0.1),
    "yaw.kd": (0.0, 2.0, 0.1),
    "climb.kp": (0.0, 10.0, 1.0),
    "climb.ki": (0.0, 5.0, 0.1),
    "climb.kd": (0.0, 2.0, 0.1),
    "forward.kp": (0.0, 1.0, 0.05),
    "forward.ki": (0.0, 1.0, 0.02),
    "forward.kd": (0.0, 1.0, 0.05),
    "lateral_gain": (0.0, 4.0, 0.5),
    "forward_slew": (0.005, 0.5, 0.05),
    "forward_smoothing": (0.05, 1.0, 0.3),
    "accel_compensation": (0.0, 2.0, 0.5),
    "search_yaw_gain": (0.0, 10.0, 2.0),
}
"""The tuned parameters: the range the search keeps each in, and a first value for 0."""


def tuning_seeds(count: int) -> list[int]:
    """``count`` reset seeds from the tuning entropy (disjoint from evaluation's)."""
    state = np.random.SeedSequence(TUNING_ENTROPY).generate_state(count, np.uint64)
    return [int(x) & (2**63 - 1) for x in state]


def get_param(config: PIDConfig, name: str) -> float:
    """A parameter by dotted name, ``"yaw.kp"`` or ``"lateral_gain"``."""
    obj: Any = config
    for part in name.split("."):
        obj = getattr(obj, part)
    return float(obj)


def set_param(config: PIDConfig, name: str, value: float) -> PIDConfig:
    """A copy of ``config`` with one parameter changed (validated)."""
    data = config.model_dump()
    parts = name.split(".")
    target = data
    for part in parts[:-1]:
        target = target[part]
    target[parts[-1]] = value
    return PIDConfig.model_validate(data)


class Evaluator:
    """Plays a controller on a fixed set of (scenario, seed) episodes, all envs in lockstep."""

    def __init__(
        self,
        episodes: int,
        max_steps: int,
        scenarios: tuple[ScenarioName, ...] = TRAINING_SCENARIOS,
        seeds: list[int] | None = None,
    ) -> None:
        self.max_steps = max_steps
        self.plan = [(s, e) for s in scenarios for e in range(episodes)]
        self.seeds = seeds if seeds is not None else tuning_seeds(len(self.plan))
        if len(self.seeds) < len(self.plan):
            raise ValueError(f"need {len(self.plan)} seeds, got {len(self.seeds)}")
        self.envs = [
            ChaseEnv(EnvConfig(scenario=scenario, max_steps=max_steps)) for scenario, _ in self.plan
        ]

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def run(self, config: PIDConfig) -> dict[str, Any]:
        """Accuracy (visible steps / max_steps) and mean distance, per scenario and overall."""
        controller = PIDController(config)
        n = len(self.envs)
        states = []
        for i, (env, (scenario, _)) in enumerate(zip(self.envs, self.plan, strict=True)):
            controller.reset(i)
            state, _ = env.reset(seed=self.seeds[i], options={"scenario": scenario.value})
            states.append(state)
        batch = np.stack(states)
        active = np.ones(n, dtype=bool)
        seen = np.zeros(n)
        distance = np.zeros(n)
        steps = np.zeros(n)
        while active.any():
            actions = controller.act(batch)
            for k in np.flatnonzero(active).tolist():
                state, _, terminated, truncated, info = self.envs[k].step(actions[k])
                batch[k] = state
                seen[k] += bool(info["visible"])
                distance[k] += float(info["distance_m"])
                steps[k] += 1
                if terminated or truncated:
                    active[k] = False
        accuracy = seen / self.max_steps
        per_scenario: dict[str, dict[str, float]] = {}
        for scenario in dict.fromkeys(s for s, _ in self.plan):
            idx = [i for i, (s, _) in enumerate(self.plan) if s is scenario]
            per_scenario[scenario.value] = {
                "accuracy": float(accuracy[idx].mean()),
                "mean_distance_m": float((distance[idx] / steps[idx]).mean()),
                "mean_episode_steps": float(steps[idx].mean()),
            }
        return {
            "score": float(accuracy.mean()),
            "mean_distance_m": float((distance / steps).mean()),
            "per_scenario": per_scenario,
        }


def tune(
    budget: int = 70,
    episodes: int = 2,
    max_steps: int = 600,
    step: float = 2.0,
    start: PIDConfig | None = None,
    params: tuple[str, ...] = tuple(TUNED),
    log: bool = True,
) -> tuple[PIDConfig, dict[str, Any]]:
    """Coordinate search over ``params``: at most ``budget`` candidate evaluations.

    Returns the best config and a report (settings, seeds, every candidate's score,
    per-scenario results of the start and the best).
    """
    began = time.perf_counter()
    evaluator = Evaluator(episodes, max_steps)
    best = start or PIDConfig()
    try:
        first = evaluator.run(best)
        best_score = first["score"]
        history: list[dict[str, Any]] = [{"candidate": 0, "change": None, "score": best_score}]
        if log:
            print(f"start: {best_score:.4f}")
        used = 1
        while used < budget and step > 1.01:
            improved = False
            for name in params:
                value = get_param(best, name)
                low, high, first_try = TUNED[name]
                trials = [value * step, value / step] if value != 0.0 else [first_try]
                for proposed in trials:
                    trial = min(max(proposed, low), high)
                    if used >= budget:
                        break
                    if trial == value:
                        continue
                    candidate = set_param(best, name, trial)
                    result = evaluator.run(candidate)
                    used += 1
                    change = f"{name}={trial:.4g}"
                    history.append({"candidate": used - 1, "change": change, **result})
                    history[-1].pop("per_scenario")
                    kept = result["score"] > best_score
                    if log:
                        mark = "kept" if kept else ""
                        print(f"[{used}/{budget}] {change}: {result['score']:.4f} {mark}")
                    if kept:
                        best, best_score, improved = candidate, result["score"], True
                        break  # the next parameter starts from the new incumbent
            if not improved:
                step = math.sqrt(step)
        final = evaluator.run(best)
    finally:
        evaluator.close()
    report = {
        "objective": "mean over episodes of visible steps / max_steps",
        "settings": {
            "budget": budget,
            "evaluations": used,
            "episodes_per_scenario": episodes,
            "max_steps": max_steps,
            "scenarios": [s.value for s in TRAINING_SCENARIOS],
            "tuning_entropy": TUNING_ENTROPY,
            "seeds": evaluator.seeds,
            "params": list(params),
            "final_step": step,
        },
        "start": {"config": (start or PIDConfig()).model_dump(), **first},
        "best": {"config": best.model_dump(), **final},
        "history": history,
        "wall_s": time.perf_counter() - began,
    }
    return best, report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/pid_tuning", help="folder for pid_tuning.json")
    parser.add_argument("--budget", type=int, default=70, help="candidate evaluations")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per scenario")
    parser.add_argument("--max-steps", type=int, default=600, help="steps per episode")
    parser.add_argument("--step", type=float, default=2.0, help="first multiplicative step")
    args = parser.parse_args(argv)
    best, report = tune(args.budget, args.episodes, args.max_steps, args.step)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "pid_tuning.json"
    path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"score {report['start']['score']:.4f} -> {report['best']['score']:.4f}")
    for name, r in report["best"]["per_scenario"].items():
        print(f"  {name:14s} accuracy {r['accuracy']:.3f}  distance {r['mean_distance_m']:.1f} m")
    print(f"wrote {path}")
    print(json.dumps(best.model_dump()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
