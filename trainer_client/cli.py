"""``chaser demo`` (and, with the trainer, ``chaser train`` / ``chaser eval``)."""

from __future__ import annotations

import argparse

from shared_schemas.config import ScenarioName


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    demo = subparsers.add_parser("demo", help="a short session against a local sim server")
    demo.add_argument("--sim", help="use this sim server instead of starting one")
    demo.add_argument("--steps", type=int, default=300)
    demo.add_argument(
        "--scenario",
        default=ScenarioName.STRAIGHT.value,
        choices=[s.value for s in ScenarioName if s is not ScenarioName.CUSTOM],
    )
    demo.add_argument("--seed", type=int, default=7)
    demo.add_argument("--out", default="runs/demo", help="where the frames go")
    demo.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from trainer_client.demo import main

    return main(args)
