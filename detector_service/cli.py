"""``chaser detector ...``: the detector's data, training and HTTP service."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import get_args

from detector_service.cpu import RequestedPrecision
from shared_schemas.detector import RequestedRuntime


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
    train_crops = sub.add_parser(
        "train-crops",
        help="train the crop stage over one-stage weights: both stages in one weights file",
    )
    from detector_service.train_crops import add_arguments as add_train_crops_arguments

    add_train_crops_arguments(train_crops)
    train_crops.set_defaults(func=_train_crops)
    evaluate = sub.add_parser(
        "evaluate", help="score weights on a split: detection rate and its breakdowns, as JSON"
    )
    from detector_service.evaluation import add_arguments as add_evaluate_arguments

    add_evaluate_arguments(evaluate)
    evaluate.set_defaults(func=_evaluate)

    ceiling = sub.add_parser(
        "ceiling",
        help="render a split again with and without the drone: how strong a trace each "
        "drone leaves over the sensor noise, the ceiling that sets on any detector, and the "
        "weights' rate by trace, as JSON",
    )
    from detector_service.ceiling import add_arguments as add_ceiling_arguments

    add_ceiling_arguments(ceiling)
    ceiling.set_defaults(func=_ceiling)

    from detector_service.settings import DEFAULT_PORT, DetectorServerSettings

    defaults = DetectorServerSettings()
    serve = sub.add_parser(
        "serve",
        help="serve the detector over HTTP (granian)",
        description="Flags beat the environment (CHASER_DETECTOR_HOST, CHASER_DETECTOR_PORT, "
        "CHASER_DETECTOR_WEIGHTS, ..., CHASER_TOKEN), which beats the defaults.",
    )
    serve.add_argument("--host", help=f"bind address (default {defaults.host}: loopback only)")
    serve.add_argument("--port", type=int, help=f"default {DEFAULT_PORT}")
    serve.add_argument("--weights", type=Path, help="weights file (default: the shipped ones)")
    serve.add_argument("--workers", type=int, help=f"processes (default {defaults.workers})")
    serve.add_argument("--threads", type=int, help=f"per worker (default {defaults.threads})")
    serve.add_argument(
        "--torch-threads", type=int, help=f"per worker (default {defaults.torch_threads})"
    )
    serve.add_argument("--max-body", type=int, help=f"bytes (default {defaults.max_body_bytes})")
    serve.add_argument("--max-pixels", type=int, help=f"per image (default {defaults.max_pixels})")
    serve.add_argument("--max-batch", type=int, help=f"frames (default {defaults.max_batch})")
    serve.add_argument(
        "--graceful-timeout", type=int, help="seconds in-flight requests get on SIGTERM"
    )
    serve.add_argument(
        "--access-log",
        action="store_true",
        default=None,
        help="log every request with its X-Request-ID (CHASER_DETECTOR_ACCESS_LOG)",
    )
    serve.add_argument(
        "--no-edge-head",
        dest="edge_head",
        action="store_false",
        default=None,
        help="return the regressed boxes unsnapped (CHASER_DETECTOR_EDGE_HEAD=false)",
    )
    serve.add_argument(
        "--no-crop-stage",
        dest="crop_stage",
        action="store_false",
        default=None,
        help="the first stage's peaks alone, not looked at again "
        "(CHASER_DETECTOR_CROP_STAGE=false)",
    )
    serve.add_argument(
        "--precision",
        choices=get_args(RequestedPrecision),
        help="the convolutions' arithmetic (default auto: bf16 where the CPU has it "
        "natively, else fp32; CHASER_DETECTOR_PRECISION)",
    )
    serve.add_argument(
        "--runtime",
        choices=get_args(RequestedRuntime),
        help="what runs the compiled graphs (default auto: onnxruntime in fp32 where it is "
        "installed, else torch; CHASER_DETECTOR_RUNTIME)",
    )
    serve.set_defaults(func=_serve)

    openapi = sub.add_parser("openapi", help="print the service's OpenAPI document")
    openapi.set_defaults(func=_openapi)


def _dataset(args: argparse.Namespace) -> int:
    from detector_service.dataset import run

    return run(args)


def _train(args: argparse.Namespace) -> int:
    from detector_service.train import run

    return run(args)


def _train_crops(args: argparse.Namespace) -> int:
    from detector_service.train_crops import run

    return run(args)


def _evaluate(args: argparse.Namespace) -> int:
    from detector_service.evaluation import run

    return run(args)


def _ceiling(args: argparse.Namespace) -> int:
    from detector_service.ceiling import run

    return run(args)


def _serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from detector_service.model import WeightsError
    from detector_service.onnx_graphs import RuntimeUnavailable
    from detector_service.serve import serve
    from detector_service.settings import DetectorServerSettings

    flags = {
        "host": args.host,
        "port": args.port,
        "weights": args.weights,
        "workers": args.workers,
        "threads": args.threads,
        "torch_threads": args.torch_threads,
        "max_body_bytes": args.max_body,
        "max_pixels": args.max_pixels,
        "max_batch": args.max_batch,
        "graceful_timeout_s": args.graceful_timeout,
        "access_log": args.access_log,
        "edge_head": args.edge_head,
        "crop_stage": args.crop_stage,
        "precision": args.precision,
        "runtime": args.runtime,
    }
    try:
        settings = DetectorServerSettings.from_env(
            {k: v for k, v in flags.items() if v is not None}
        )
        serve(settings)
    except (ValidationError, WeightsError, RuntimeUnavailable) as exc:
        print(f"chaser detector serve: {exc}", file=sys.stderr)
        return 2
    return 0


def _openapi(args: argparse.Namespace) -> int:
    from shared_schemas.openapi import DETECTOR_ROUTES, build_openapi
    from shared_schemas.version import PACKAGE_VERSION

    doc = build_openapi("chaser detector service", PACKAGE_VERSION, DETECTOR_ROUTES)
    print(json.dumps(doc, indent=2))
    return 0
