"""``chaser detector ...``: the detector's data (and, with issue 3, its training and service)."""

from __future__ import annotations

import argparse


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    detector = subparsers.add_parser("detector", help="the drone detector")
    sub = detector.add_subparsers(dest="detector_command", required=True)
    dataset = sub.add_parser(
        "dataset", help="render a labelled YOLO-layout dataset from the sim's own camera"
    )
    from detector_service.dataset import add_arguments

    add_arguments(dataset)
    dataset.set_defaults(func=_dataset)


def _dataset(args: argparse.Namespace) -> int:
    from detector_service.dataset import run

    return run(args)
