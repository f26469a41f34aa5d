"""Training of the CenterNet-style detector on a YOLO-layout dataset.

The frames come from ``detector_service.data`` (native sizes, crops of larger frames),
the targets and losses from ``detector_service.loss``; after training, the val split
is scored by ``detector_service.evaluation``.

``python -m detector_service.train --data DIR --out FILE [--epochs N ...]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, PositiveInt
from torch.utils.data import DataLoader, get_worker_info

from detector_service.cpu import (
    RequestedPrecision,
    add_training_precision_option,
    training_precision,
)
from detector_service.data import DatasetError, ResolutionBatchSampler, YoloDataset
from detector_service.evaluation import evaluate
from detector_service.loss import RegressArea, detection_loss
from detector_service.model import (
    CenterNet,
    DetectorConfig,
    DetectorError,
    count_parameters,
    load_weights,
    save_weights,
    weights_extra,
)
from detector_service.refine import WindowSampler, projection_loss
from detector_service.schedule import FIT_EVERY_STEPS, OneCycle, fit_to_time


class TrainDetectorConfig(BaseModel):
    """One training run; everything that decides the weights, so a run can be repeated."""

    model_config = ConfigDict(extra="forbid")

    data: Path = Field(Path("data/detector"), description="dataset folder (YOLO layout)")
    out: Path = Field(Path("detector_service/weights/detector.pt"), description="weights")
    epochs: int = Field(30, ge=1)
    batch: int = Field(32, ge=1)
    lr: float = Field(3e-3, gt=0.0, description="AdamW peak learning rate (cosine decay)")
    weight_decay: float = Field(1e-4, ge=0.0)
    seed: int = Field(0, ge=0)
    threads: int = Field(2, ge=1, description="torch intra-op threads")
    workers: int = Field(
        0,
        ge=0,
        description="loader processes that read and augment frames while the model "
        "trains (0: in the training loop); reading the PNGs is about half of a step here",
    )
    cache_frames: bool = Field(
        False,
        description="decode every train frame into memory before the clock starts "
        "(3 bytes a pixel: 9 GB for the shipped 15 000-frame split, which loader "
        "processes share from the fork), so reading one is a crop, not a PNG decode",
    )
    precision: RequestedPrecision = Field(
        "fp32",
        description="arithmetic of the forward pass: bf16 runs it under torch's CPU "
        "autocast (convolutions in bfloat16, the weights, BatchNorm statistics and losses "
        "in float32), about 1.5x faster a step where the CPU has AVX-512 BF16 and several "
        "times slower where it is emulated; auto: bf16 where it is native, else fp32 "
        "(the run record's precision says which ran)",
    )
    channels_last: bool = Field(
        True,
        description="train in the channels-last memory layout (the one the served "
        "model runs in): the same sums in another order, so other floats, not better "
        "or worse ones; about 1.2-1.3x faster a step here, and what bf16 needs to pay",
    )
    max_minutes: float = Field(
        50.0,
        gt=0.0,
        description="time limit: the learning-rate cycle is refitted to end by it at the "
        "speed measured so far (a run that fits keeps its planned steps)",
    )
    max_steps: int | None = Field(None, ge=1, description="stop after this many steps")
    size_weight: float = Field(1.0, ge=0.0, description="L1 weight of the log-size loss")
    offset_weight: float = Field(1.0, ge=0.0, description="L1 weight of the offset loss")
    iou_weight: float = Field(
        0.0,
        ge=0.0,
        description="weight of a GIoU loss on the box decoded at each centre: the size "
        "and offset L1s do not see that a 1 px error halves the IoU of a 3 px box",
    )
    regress_area: RegressArea = Field(
        "centre",
        description="cells that learn the box: the centre only, or its neighbourhood too "
        "(see make_targets)",
    )
    min_radius: int = Field(
        0, ge=0, description="least Gaussian radius of the heatmap target, in cells"
    )
    negative_weight: float = Field(
        1.0,
        gt=0.0,
        description="weight of the focal loss's background term: above 1 it cools the "
        "empty frames' heatmaps, which neighbourhood targets warm",
    )
    refine_weight: float = Field(
        1.0, ge=0.0, description="weight of the edge head's projection loss (when it has one)"
    )
    refine_jitter: int = Field(
        4, ge=0, description="most pixels a training window's centre is moved off the box's"
    )
    freeze_detector: bool = Field(
        False,
        description="train only the edge head, the rest as loaded by ``init`` (a second stage)",
    )
    init: Path | None = Field(None, description="start from these weights (fine-tuning)")
    flip_prob: float = Field(0.5, ge=0.0, le=1.0)
    crop: tuple[PositiveInt, PositiveInt] | None = Field(
        (160, 120),
        description="(width, height) training crops of larger frames, placed to hold the "
        "whole box; None trains every frame whole",
    )
    brightness: tuple[float, float] = Field((0.7, 1.3), description="random gain range")
    evaluate_val: bool = Field(True, description="evaluate the val split after training")
    model: DetectorConfig = Field(default_factory=DetectorConfig)


# ---- training -----------------------------------------------------------------------------


def train(
    config: TrainDetectorConfig, clock: Callable[[], float] = time.perf_counter
) -> dict[str, Any]:
    """Train, save the weights atomically to ``config.out``, and return a summary.

    ``clock`` measures the time limit; a test passes a fake one to make it exact.
    """
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    if config.freeze_detector and (config.init is None or not config.model.refine_channels):
        raise DetectorError(
            "freeze_detector trains only the edge head: it needs init weights "
            "and refine_channels > 0"
        )
    model = CenterNet(config.model)
    if config.init is not None:
        _load_init(model, config.init)
    if config.channels_last:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    refine = (
        WindowSampler(
            config.model.refine_window, config.model.refine_max_size, config.refine_jitter
        )
        if model.refine is not None
        else None
    )
    dataset = YoloDataset(
        config.data,
        "train",
        stride=config.model.stride,
        augment=True,
        flip_prob=config.flip_prob,
        brightness=config.brightness,
        seed=config.seed,
        crop=config.crop,
        regress_area=config.regress_area,
        min_radius=config.min_radius,
        refine=refine,
        cache=config.cache_frames,
    )
    if len(dataset) == 0:
        raise DatasetError(f"{config.data}: the train split is empty")
    precision = training_precision(config.precision, "chaser detector train")
    decode_start = clock()
    if config.cache_frames:  # before the clock starts: it times training, not decoding
        dataset.preload(threads=config.threads)
    decode_seconds = clock() - decode_start
    sampler = ResolutionBatchSampler(dataset, config.batch, seed=config.seed)
    loader = DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=config.workers,
        persistent_workers=config.workers > 0,  # each worker's draws go on across epochs
        worker_init_fn=_seed_worker,
    )
    epoch_steps = config.epochs * len(sampler)
    planned = epoch_steps if config.max_steps is None else min(epoch_steps, config.max_steps)
    trained = model.refine if config.freeze_detector and model.refine is not None else model
    optimiser = torch.optim.AdamW(
        trained.parameters(), lr=config.lr, weight_decay=config.weight_decay
    )
    schedule = OneCycle(optimiser, config.lr, max(planned, 2))
    # The shortest the cycle was fitted to: the planned length unless the clock ever
    # refitted it, and only then does the run depend on the machine's speed.
    shortest = schedule.total_steps
    budget_s = config.max_minutes * 60.0
    start = clock()
    steps = images = 0
    epoch_losses: list[float] = []
    step_losses: list[float] = []
    stopped = "epochs"
    model.eval()  # a frozen detector keeps its BatchNorm statistics
    trained.train()
    for _ in range(config.epochs):
        running, batches = 0.0, 0
        for batch in loader:
            if config.channels_last:
                batch["image"] = batch["image"].contiguous(memory_format=torch.channels_last)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                losses = _losses(model, batch, config)
            optimiser.zero_grad(set_to_none=True)
            losses["loss"].backward()
            optimiser.step()
            value = float(losses["loss"].detach())
            step_losses.append(value)
            running += value
            batches += 1
            steps += 1
            images += int(batch["image"].shape[0])
            elapsed = clock() - start
            if (
                steps % FIT_EVERY_STEPS == 0
                and (fitted := fit_to_time(steps, elapsed, budget_s)) is not None
            ):
                schedule.fit(fitted)  # a slow machine ends the cycle early
                shortest = min(shortest, schedule.total_steps)
            if steps >= min(planned, schedule.total_steps) or elapsed > budget_s:
                stopped = _stop_reason(steps, epoch_steps, planned)
                break
            schedule.set(steps)
        epoch_losses.append(running / max(batches, 1))
        elapsed = clock() - start
        print(
            f"epoch {len(epoch_losses)}: loss {epoch_losses[-1]:.4f}, {steps} steps, "
            f"{images / elapsed:.0f} images/s, {elapsed / 60:.1f} min",
            file=sys.stderr,
            flush=True,
        )
        if stopped != "epochs":
            break
    seconds = clock() - start
    model.eval()
    model.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]  # as saved before
    summary: dict[str, Any] = {
        "out": str(config.out),
        "seed": config.seed,
        "parameters": count_parameters(model),
        "epochs": len(epoch_losses),
        "steps": steps,
        "schedule_steps": schedule.total_steps,
        "shortest_schedule_steps": shortest,
        "stopped_by": stopped,
        "seconds": round(seconds, 2),
        "decode_seconds": round(decode_seconds, 2),
        "images_per_s": round(images / seconds, 1) if seconds > 0 else None,
        "precision": precision,
        "epoch_losses": [round(v, 5) for v in epoch_losses],
        "step_losses": [round(v, 5) for v in step_losses],
    }
    run = {
        k: summary[k]
        for k in (
            "epochs",
            "steps",
            "schedule_steps",
            "shortest_schedule_steps",
            "stopped_by",
            "seconds",
            "decode_seconds",
            "images_per_s",
            "precision",
        )
    }
    extra: dict[str, Any] = {"train": config.model_dump(mode="json"), "run": run}
    if config.init is not None:  # the stage before, so a two-stage card tells both
        extra["init"] = _init_extra(config.init)
    save_weights(config.out, model, extra=extra)
    if config.evaluate_val and (config.data / "meta" / "val.jsonl").is_file():
        summary["val"] = evaluate(config.out, config.data, "val")
    return summary


def _seed_worker(worker: int) -> None:
    """A loader worker's own augmentation stream: a copied generator would repeat
    another worker's crops, flips and gains."""
    info = get_worker_info()
    assert info is not None  # called by the DataLoader in a worker
    dataset = info.dataset
    assert isinstance(dataset, YoloDataset)
    dataset.rng = np.random.default_rng([info.seed % 2**32, worker])


def _stop_reason(steps: int, epoch_steps: int, planned: int) -> str:
    """Which limit ended a run: any stop before the planned steps is the clock's."""
    if steps < planned:
        return "max_minutes"
    return "epochs" if planned == epoch_steps else "max_steps"


def _load_init(model: CenterNet, path: Path) -> None:
    """``path``'s weights into ``model``; an edge head the file lacks keeps its init."""
    state = load_weights(path).state_dict()
    own = model.state_dict()
    resized = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
    if resized:  # another width (--channels): load_state_dict would raise a torch error
        raise DetectorError(f"{path}: weights of other widths than the model ({resized[0]}, ...)")
    missing, unexpected = model.load_state_dict(state, strict=False)
    foreign = unexpected + [k for k in missing if not k.startswith("refine.")]
    if foreign:
        raise DetectorError(f"{path}: weights do not match the model ({', '.join(foreign)})")


def _init_extra(path: Path) -> dict[str, Any]:
    """The training record saved in the ``init`` weights (empty when they have none)."""
    record = weights_extra(path)
    return {k: record[k] for k in ("train", "run", "init") if k in record}


def _detection_terms(
    outputs: torch.Tensor, batch: dict[str, torch.Tensor], config: TrainDetectorConfig
) -> dict[str, torch.Tensor]:
    return detection_loss(
        outputs.float(),  # the losses in float32 under bf16 autocast
        batch,
        config.size_weight,
        config.offset_weight,
        config.iou_weight,
        config.model.stride,
        config.negative_weight,
    )


def _losses(
    model: CenterNet, batch: dict[str, torch.Tensor], config: TrainDetectorConfig
) -> dict[str, torch.Tensor]:
    """The detection loss, plus the edge head's (``refine``) when the model has one."""
    if model.refine is None:
        return _detection_terms(model(batch["image"]), batch, config)
    if config.freeze_detector:
        with torch.no_grad():
            features = model.features(batch["image"])
        losses = {"loss": features.outputs.new_zeros(())}
    else:
        features = model.features(batch["image"])
        losses = _detection_terms(features.outputs, batch, config)
    valid = batch["refine_valid"]
    keep = [n for n, v in enumerate(valid.tolist()) if v > 0]
    if keep:
        origins = batch["refine_origin"].tolist()
        windows = [(n, int(origins[n][0]), int(origins[n][1])) for n in keep]
        logits = model.refine_logits(features, windows)
        edge = projection_loss(
            logits.float(), batch["refine_cols"][keep], batch["refine_rows"][keep], valid[keep]
        )
    else:
        edge = losses["loss"].new_zeros(())
    losses["refine"] = edge
    losses["loss"] = losses["loss"] + config.refine_weight * edge
    return losses


# ---- command line -------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``chaser detector train`` (and ``python -m detector_service.train``)."""
    d = TrainDetectorConfig()
    parser.add_argument("--data", type=Path, required=True, help="dataset folder")
    parser.add_argument("--out", type=Path, required=True, help="weights file to write")
    parser.add_argument("--epochs", type=int, default=d.epochs)
    parser.add_argument("--batch", type=int, default=d.batch)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--threads", type=int, default=d.threads)
    parser.add_argument(
        "--workers", type=int, default=d.workers, help="loader processes (0: in the loop)"
    )
    parser.add_argument(
        "--cache-frames",
        action="store_true",
        help="decode the train frames into memory before training (9 GB for the shipped data)",
    )
    add_training_precision_option(parser, d.precision)
    parser.add_argument(
        "--max-minutes",
        type=float,
        default=d.max_minutes,
        help="time limit: the learning-rate cycle is refitted to end by it",
    )
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--iou-weight", type=float, default=d.iou_weight, help="GIoU loss")
    parser.add_argument(
        "--regress-area", choices=["centre", "neighbourhood"], default=d.regress_area
    )
    parser.add_argument("--min-radius", type=int, default=d.min_radius, help="heatmap, cells")
    parser.add_argument(
        "--negative-weight", type=float, default=d.negative_weight, help="focal background"
    )
    parser.add_argument(
        "--refine-channels",
        type=int,
        default=None,
        help="edge head width, 0 for none (default: as the --init weights, else none)",
    )
    parser.add_argument("--refine-weight", type=float, default=d.refine_weight)
    parser.add_argument(
        "--crop",
        type=_crop,
        default=d.crop,
        help="WIDTH,HEIGHT of the training crops of larger frames, e.g. 160,120 (the "
        "default), or 'none' to train every frame whole",
    )
    parser.add_argument(
        "--freeze-detector",
        action="store_true",
        help="train only the edge head over the --init weights",
    )
    parser.add_argument(
        "--channels",
        type=_channels,
        default=None,
        help="backbone widths at strides 2, 4, 8, 16, e.g. 8,16,64,128 "
        "(default: as the --init weights, else the model's default)",
    )
    parser.add_argument(
        "--stride",
        type=int,
        choices=(2, 4),
        default=None,
        help="output stride (default: as the --init weights, else 4)",
    )
    parser.add_argument(
        "--head-channels",
        type=int,
        default=None,
        help="width of the head (default: as the --init weights, else the model's default)",
    )
    parser.add_argument("--init", type=Path, default=None, help="fine-tune these weights")
    parser.add_argument("--eval-split", default="test", help="split evaluated after training")


def _channels(text: str) -> tuple[int, ...]:
    """``--channels``: four comma-separated widths."""
    return _integers(text, 4, "8,16,48,96")


def _crop(text: str) -> tuple[int, ...] | None:
    """``--crop``: WIDTH,HEIGHT, or ``none``."""
    return None if text.strip().lower() == "none" else _integers(text, 2, "160,120, or none")


def _integers(text: str, count: int, example: str) -> tuple[int, ...]:
    """``count`` comma-separated integers. Their bounds are the config fields' own, so a
    value under one is refused by the field's name, from the CLI as from Python."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected {count} comma-separated integers, e.g. {example}"
        )
    return values


def _architecture(
    init: Path | None,
    refine_channels: int | None,
    channels: tuple[int, int, int, int] | None = None,
    stride: int | None = None,
    head_channels: int | None = None,
) -> DetectorConfig:
    """The ``init`` weights' architecture (the default without), with what was asked for.

    A width that differs from ``init``'s is refused by the loading, not here.
    """
    config = load_weights(init).config if init is not None else DetectorConfig()
    asked = {
        "refine_channels": refine_channels,
        "channels": channels,
        "stride": stride,
        "head_channels": head_channels,
    }
    update = {name: value for name, value in asked.items() if value is not None}
    # Validated, so a width under the field's bound is refused by name.
    return DetectorConfig.model_validate({**config.model_dump(), **update})


def _config_of(args: argparse.Namespace) -> TrainDetectorConfig:
    return TrainDetectorConfig(
        data=args.data,
        out=args.out,
        epochs=args.epochs,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        workers=args.workers,
        cache_frames=args.cache_frames,
        precision=args.precision,
        max_minutes=args.max_minutes,
        max_steps=args.max_steps,
        iou_weight=args.iou_weight,
        regress_area=args.regress_area,
        min_radius=args.min_radius,
        negative_weight=args.negative_weight,
        refine_weight=args.refine_weight,
        crop=args.crop,
        freeze_detector=args.freeze_detector,
        init=args.init,
        model=_architecture(
            args.init, args.refine_channels, args.channels, args.stride, args.head_channels
        ),
        evaluate_val=args.eval_split != "val",  # evaluated below, not twice
    )


def run(args: argparse.Namespace) -> int:
    try:
        config = _config_of(args)
    except ValueError as exc:  # pydantic's ValidationError among them
        print(f"chaser detector train: {exc}", file=sys.stderr)
        return 2
    summary = train(config)
    summary.pop("step_losses")
    if (config.data / "meta" / f"{args.eval_split}.jsonl").is_file():
        summary[args.eval_split] = evaluate(config.out, config.data, args.eval_split)
    print(json.dumps(summary, indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m detector_service.train", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
