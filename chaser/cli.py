"""The ``chaser`` command: one entry point, a subcommand per component."""

from __future__ import annotations

import argparse
import sys

from sim_server import cli as sim_cli
from trainer_client import cli as trainer_cli


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="chaser", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim_cli.add_commands(sub)
    trainer_cli.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
