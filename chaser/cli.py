"""The ``chaser`` command: one entry point, a subcommand per component."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

COMMANDS: dict[str, str] = {
    "sim": "sim_server.cli",
    "demo": "trainer_client.cli",
    "train": "trainer_client.cli",
    "eval": "trainer_client.cli",
    "fly": "trainer_client.cli",
    "detector": "detector_service.cli",
}
"""Which module registers each subcommand. Only the one asked for is imported, so a
``chaser sim serve`` never pays for torch (about a second and 200 MB a process)."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of ``command`` alone when it is known, else of every command (help)."""
    parser = argparse.ArgumentParser(prog="chaser", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    wanted = [COMMANDS[command]] if command in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    for module in wanted:
        importlib.import_module(module).add_commands(sub)
    return parser


def _exit_on_sigterm(signum: int, frame: object) -> None:
    """SIGTERM unwinds like Ctrl-C: servers a command started are stopped on the way out."""
    sys.exit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _exit_on_sigterm)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
