"""Detector training speed, side by side in one run; prints one JSON object.

Each variant is a real ``detector_service.train.train`` run of the shipped recipe as
its model card records it (model, losses, 160x120 crops, batch 32), with the loader,
threads, layout and precision of the variant, over the first
``--frames`` frames of a dataset's train split, for ``--steps`` steps:

* ``workers_0_threads_2``: frames read in the training loop, two torch threads;
* ``workers_1_threads_1``: one loader process reads ahead, one torch thread (what
  ``make detector`` ran before ``--cache-frames``);
* ``cache_threads_2``: frames decoded into memory before training, two torch
  threads. Its figure counts the decoding: with the defaults (320 frames, 200 steps:
  20 epochs) it is a twentieth of the run's frames, as over 30 epochs it is a
  thirtieth (60 for the shipped recipe);
* ``cache_threads_2_bf16``: the same with the forward pass under bfloat16 autocast
  (``--precision bf16``).

Every variant trains in the channels-last layout, as ``train`` does by default;
``*_contiguous`` are the two loaders of the 30-epoch weights shipped until
2026-12-20, in the layout they were trained in (``channels_last=False``); the first,
their training run's, is what the ratios are taken against.

Usage: ``python bench/detector_training.py [--data data/detector] [--frames 320]
[--steps 200]``. Without ``--data`` it first generates ``--frames`` frames the way
``make detector``'s dataset is made (its resolutions and textures; about 40 s).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path
from typing import Any

import torch

from detector_service.card import SHIPPED_CARD
from detector_service.data import read_meta
from detector_service.dataset import DatasetConfig, generate
from detector_service.train import TrainDetectorConfig, train

LOADER = {"workers": 1, "threads": 1, "cache_frames": False}
IN_LOOP = {"workers": 0, "threads": 2, "cache_frames": False}
CACHE = {"workers": 0, "threads": 2, "cache_frames": True}
CONTIGUOUS_FP32 = {"channels_last": False, "precision": "fp32"}
CHANNELS_LAST_FP32 = {"channels_last": True, "precision": "fp32"}
VARIANTS: dict[str, dict[str, Any]] = {
    "workers_1_threads_1_contiguous": {**LOADER, **CONTIGUOUS_FP32},
    "cache_threads_2_contiguous": {**CACHE, **CONTIGUOUS_FP32},
    "workers_0_threads_2": {**IN_LOOP, **CHANNELS_LAST_FP32},
    "workers_1_threads_1": {**LOADER, **CHANNELS_LAST_FP32},
    "cache_threads_2": {**CACHE, **CHANNELS_LAST_FP32},
    "cache_threads_2_bf16": {**CACHE, "channels_last": True, "precision": "bf16"},
}
"""Each variant sets every option that decides the speed, whatever the card's recipe says."""
BASELINE = "workers_1_threads_1_contiguous"


def first_frames(data: Path, frames: int, into: Path) -> Path:
    """A dataset folder whose train split is ``data``'s first ``frames`` (links, no copies)."""
    records = read_meta(data, "train")[:frames]
    (into / "meta").mkdir(parents=True)
    (into / "meta" / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    for folder in ("images", "labels"):
        (into / folder).symlink_to((data / folder).resolve())
    return into


def images_per_s(
    recipe: dict[str, Any], data: Path, steps: int, variant: dict[str, Any], out: Path
) -> float:
    """``recipe`` (a model card's ``train`` record) with this run's data, steps and loader."""
    run = {"data": data, "out": out, "epochs": 10_000, "max_steps": steps, "max_minutes": 60.0}
    config = TrainDetectorConfig.model_validate(
        {**recipe, **run, "evaluate_val": False, "init": None, **variant}
    )
    summary = train(config)
    # The decoding ahead of the clock (--cache-frames) is part of what the run costs;
    # the run's own rate is over its training clock only.
    images = summary["images_per_s"] * summary["seconds"]
    rate: float = images / (summary["seconds"] + summary["decode_seconds"])
    return round(rate, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", type=Path, default=None, help="default: generate")
    parser.add_argument("--frames", type=int, default=320)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    result: dict[str, Any] = {
        "machine": f"{platform.machine()}, Python {platform.python_version()}",
        "torch": torch.__version__,
        "frames": args.frames,
        "steps": args.steps,
    }
    with tempfile.TemporaryDirectory() as tmp:
        if args.data is None:
            args.data = Path(tmp) / "generated"
            generate(DatasetConfig(out=args.data, train=args.frames, val=0, test=0, seed=1))
        data = first_frames(args.data, args.frames, Path(tmp) / "data")
        recipe = json.loads(SHIPPED_CARD.read_text())["train"]
        rates = {
            name: images_per_s(recipe, data, args.steps, variant, Path(tmp) / f"{name}.pt")
            for name, variant in VARIANTS.items()
        }
    result["images_per_s"] = rates
    result[f"ratio_to_{BASELINE}"] = {
        name: round(rate / rates[BASELINE], 2) for name, rate in rates.items()
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
