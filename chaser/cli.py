"""The ``chaser`` command: one entry point, a subcommand per component."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from detector_service import cli as detector_cli
from sim_server import cli as sim_cli
from trainer_client import cli as trainer_cli


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="chaser", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim_cli.add_commands(sub)
    trainer_cli.add_commands(sub)
    detector_cli.add_commands(sub)
    return parser


def _exit_on_sigterm(signum: int, frame: object) -> None:
    """SIGTERM unwinds like Ctrl-C: servers a command started are stopped on the way out."""
    sys.exit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _exit_on_sigterm)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
