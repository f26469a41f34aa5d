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
from pathlib import Path

from trainer_client.local_server import LocalSimServer


def main(args: argparse.Namespace) -> int:
    from trainer_client.cli import print_summary
    from trainer_client.evaluate import EvalConfig, evaluate
    from trainer_client.policy import SHIPPED_POLICY
    from trainer_client.training import TrainConfig, run

    out = Path(args.out)
    with contextlib.ExitStack() as stack:
        if args.sim:
            urls = [u.strip() for u in args.sim.split(",") if u.strip()]
        else:
            print(f"starting {args.servers} sim server(s) on loopback ...")
            urls = [stack.enter_context(LocalSimServer()) for _ in range(args.servers)]
        print("sim servers: " + ", ".join(urls))
        policy, train_run = "shipped", SHIPPED_POLICY.parent / "shipped_run"
        if args.train:
            train_run = out / "train"
            print(f"training a fresh policy for {args.train_steps} steps into {train_run} ...")
            config = TrainConfig(sims=urls, steps=args.train_steps, out=train_run)
            run(config)
            policy = str(train_run)
        scenarios = [s.strip() for s in args.scenario.split(",") if s.strip()]
        print(f"evaluating {policy} and the PID on {', '.join(scenarios)} ...")
        metrics = evaluate(
            EvalConfig(
                policy=policy,
                compare="pid",
                sims=urls,
                scenarios=scenarios,
                episodes=args.episodes,
                out=out / "eval",
                train_run=train_run if train_run.exists() else None,
            )
        )
    print_summary({n: e["scenarios"] for n, e in metrics["controllers"].items()})
    print(f"report: {metrics['report']} (and report.html beside it)")
    return 0
