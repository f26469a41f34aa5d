"""``chaser demo`` (``make demo``): the project's main job on one machine, on loopback.

Starts sim servers on free loopback ports, evaluates the shipped DDPG policy and
the PID baseline on every scenario of the paper (the eight named ones, the mixed
track and the endurance run), writes the report with its figures, and prints where
it is. With ``--train`` (``make demo TRAIN=1``) it first trains a fresh policy for a
few minutes against the same servers and evaluates that one instead.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
from pathlib import Path

from trainer_client.local_server import LocalSimServer


def main(args: argparse.Namespace) -> int:
    from trainer_client.cli import print_summary, split_list
    from trainer_client.evaluate import EvalConfig, EvalError, evaluate
    from trainer_client.policy import RECIPE, SHIPPED_POLICY, PolicyError
    from trainer_client.training import TrainConfig, run

    out = Path(args.out)
    with contextlib.ExitStack() as stack:
        if args.sim:
            urls = split_list(args.sim)
        else:
            print(f"starting {args.servers} sim server(s) on loopback ...")
            urls = [stack.enter_context(LocalSimServer()) for _ in range(args.servers)]
        print("sim servers: " + ", ".join(urls))
        policy, train_run = "shipped", SHIPPED_POLICY.parent / "shipped_run"
        if args.train:
            train_run = out / "train"
            shutil.rmtree(train_run, ignore_errors=True)  # the demo's own previous run
            print(f"training a fresh policy for {args.train_steps} steps into {train_run} ...")
            recipe = json.loads(RECIPE.read_text())  # the shipped policy's settings
            training = TrainConfig.model_validate(
                {**recipe, "sims": urls, "steps": args.train_steps, "out": train_run}
            )
            run(training)
            policy = str(train_run)
        scenarios = split_list(args.scenario)
        print(f"evaluating {policy} and the PID on {', '.join(scenarios)} ...")
        config = EvalConfig(
            policy=policy,
            compare="pid",
            sims=urls,
            scenarios=scenarios,
            episodes=args.episodes,
            out=out / "eval",
            train_run=train_run if train_run.exists() else None,
        )
        try:
            metrics = evaluate(config)
        except (EvalError, PolicyError) as exc:
            print(f"chaser demo: {exc}", file=sys.stderr)
            return 2
    print_summary({n: e["scenarios"] for n, e in metrics["controllers"].items()})
    print(f"report: {metrics['report']} (and report.html beside it)")
    return 0
