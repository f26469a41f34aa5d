"""``chaser detector ...``: the detector's data and training (the service is issue 3's rest)."""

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
    train = sub.add_parser("train", help="train the CenterNet-style detector on such a dataset")
    from detector_service.train import add_arguments as add_train_arguments

    add_train_arguments(train)
    train.set_defaults(func=_train)


def _dataset(args: argparse.Namespace) -> int:
    from detector_service.dataset import run

    return run(args)


def _train(args: argparse.Namespace) -> int:
    from detector_service.train import run

    return run(args)
