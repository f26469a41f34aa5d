"""Training of the crop stage over trained one-stage weights (``detector_service.crops``).

The one-stage detector is run over the train split first and its best peaks become
windows, so the crop stage learns on the peaks it will be shown: the drone's peaks
(scored 1, with the drone's box as the target) and the scene's (scored 0). A few
windows per drone centred near its label, at jittered scales, add positives the
one-stage network missed. The one-stage weights are kept as they are; the result is
one weights file with both stages.

``chaser detector train-crops --data DIR --weights ONE_STAGE.pt --out BOTH.pt``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, PositiveInt

from detector_service.cpu import (
    RequestedPrecision,
    add_training_precision_option,
    training_precision,
)
from detector_service.crops import (
    CropStageConfig,
    crop_windows,
    log_scales,
    peak_windows_geometry,
    window_sides,
    window_targets,
)
from detector_service.data import DatasetError, YoloDataset
from detector_service.loss import box_giou
from detector_service.model import (
    CenterNet,
    CropNet,
    Detector,
    DetectorError,
    count_parameters,
    load_weights,
    save_weights,
    weights_extra,
)
from shared_schemas.detector import Precision

PEAK_FLOOR = 0.01
"""Peaks under this one-stage confidence make no window: they cannot reach any
threshold the card chooses (over 0.1, and a crop-stage box's confidence is at most the
square root of its peak's)."""


class TrainCropsConfig(BaseModel):
    """One crop-stage run; everything that decides the weights, so a run can be repeated."""

    model_config = ConfigDict(extra="forbid")

    data: Path = Field(Path("data/detector"), description="dataset folder (YOLO layout)")
    weights: Path = Field(
        Path("detector_service/weights/detector.pt"), description="the one-stage weights"
    )
    out: Path = Field(Path("runs/crops/detector.pt"), description="weights with both stages")
    stage: CropStageConfig = Field(default_factory=CropStageConfig)
    epochs: int = Field(12, ge=1)
    batch: int = Field(256, ge=1)
    lr: float = Field(3e-3, gt=0.0, description="AdamW peak learning rate (one cycle)")
    weight_decay: float = Field(1e-4, ge=0.0)
    seed: int = Field(0, ge=0)
    threads: int = Field(2, ge=1, description="torch intra-op threads")
    jitter_windows: int = Field(
        2, ge=0, description="windows per drone centred near its label, besides the peaks"
    )
    flip_prob: float = Field(0.5, ge=0.0, le=1.0)
    brightness: tuple[float, float] = Field((0.7, 1.3), description="random gain range")
    box_weight: float = Field(0.5, ge=0.0, description="smooth L1 of the box, window pixels")
    giou_weight: float = Field(2.0, ge=0.0)
    precision: RequestedPrecision = Field(
        "auto",
        description="the forward pass in float32 or under bfloat16 autocast; auto: bf16 "
        "where the CPU has it natively, else fp32 (the run record's precision says which ran)",
    )
    max_steps: PositiveInt | None = Field(None, description="stop early (tests, timing)")


@dataclass(frozen=True, slots=True)
class Windows:
    """The training windows of a split, one row each."""

    pixels: np.ndarray
    """``(K, win, win, 3)`` uint8."""
    log_scales: np.ndarray
    """``(K,)``: each window's ``crops.log_scales``."""
    positive: np.ndarray
    """``(K,)`` bool: a drone is centred in the window."""
    targets: np.ndarray
    """``(K, 4)``: the drone's box in window pixels from the window's centre."""
    from_peaks: int
    """How many of the rows are the one-stage peaks (the rest: jittered labels)."""


def peak_windows(
    detector: Detector,
    data: YoloDataset,
    stage: CropStageConfig,
    jitter_windows: int,
    rng: np.random.Generator,
    batch: int = 16,
) -> Windows:
    """The windows of every frame's best peaks, and ``jitter_windows`` per drone around
    its label, of the whole split.

    Frames go through the detector 16 of one size at a time: the card's 15 000 train
    frames took 3.2 min so on two threads, against 8.5 min in two processes of one
    thread each taking a frame at a time. The windows are written into one array sized
    for the most there can be: a hundred thousand small arrays kept while the network's
    large buffers come and go fragment the heap (a process grew to 17 GB so).
    """
    per_frame = stage.top_k + jitter_windows
    win = stage.window
    pixels = np.empty((len(data) * per_frame, win, win, 3), dtype=np.uint8)
    sides = np.empty(len(pixels), dtype=np.float32)
    positive = np.empty(len(pixels), dtype=bool)
    targets = np.empty((len(pixels), 4), dtype=np.float32)
    rows = 0
    from_peaks = 0

    def add(image: np.ndarray, boxes: list[Any], centres: np.ndarray, side: np.ndarray) -> None:
        nonlocal rows
        k = len(centres)
        pixels[rows : rows + k] = crop_windows(image, centres, side, win)
        sides[rows : rows + k] = side
        positive[rows : rows + k], targets[rows : rows + k] = window_targets(
            boxes, centres, side, win
        )
        rows += k

    by_size: dict[tuple[int, int], list[int]] = defaultdict(list)
    for i in range(len(data)):
        by_size[data.native_resolution(i)].append(i)
    for indices in by_size.values():
        for start in range(0, len(indices), batch):
            chunk = indices[start : start + batch]
            images = [data.image(i) for i in chunk]
            for i, image, found in zip(
                chunk, images, detector.detect_batch(images, PEAK_FLOOR), strict=True
            ):
                boxes = data.boxes(i)
                peaks = np.array([d.box() for d in found[: stage.top_k]], dtype=np.float32)
                if len(peaks):
                    add(image, boxes, *peak_windows_geometry(stage, peaks))
                    from_peaks += len(peaks)
                if boxes and jitter_windows:
                    add(image, boxes, *_jittered(boxes[0], stage, jitter_windows, rng))
    return Windows(
        pixels[:rows], log_scales(sides[:rows], win), positive[:rows], targets[:rows], from_peaks
    )


def _jittered(
    box: tuple[float, float, float, float],
    stage: CropStageConfig,
    count: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Centres and sides of ``count`` windows near ``box``: the centre moved by up to
    1.5 px plus a fifth of the box, the size scaled by up to e^±0.5, as a peak's are."""
    x0, y0, x1, y1 = box
    size = max(x1 - x0, y1 - y0)
    reach = 1.5 + 0.2 * size
    centres = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0]) + rng.uniform(
        -reach, reach, size=(count, 2)
    )
    sizes = size * np.exp(rng.uniform(-0.5, 0.5, size=count))
    return centres.astype(np.float32), window_sides(stage, sizes)


def crop_loss(
    outputs: torch.Tensor,
    positive: torch.Tensor,
    targets: torch.Tensor,
    box_weight: float,
    giou_weight: float,
) -> dict[str, torch.Tensor]:
    """Binary cross-entropy of the logit, and the box's smooth L1 and GIoU on the
    windows with a drone."""
    score = F.binary_cross_entropy_with_logits(outputs[:, 0], positive.float())
    mine = positive.bool()
    if bool(mine.any()):
        box = F.smooth_l1_loss(outputs[mine, 1:], targets[mine], beta=0.5)
        giou = (1.0 - box_giou(outputs[mine, 1:], targets[mine])).mean()
    else:
        box = giou = outputs.sum() * 0.0
    total = score + box_weight * box + giou_weight * giou
    return {"loss": total, "score": score, "box": box, "giou": giou}


def train_crops(config: TrainCropsConfig) -> dict[str, Any]:
    """Extract the windows, train the crop stage, save both stages to ``config.out``."""
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    precision = training_precision(config.precision, "chaser detector train-crops")
    one_stage = load_weights(config.weights)
    if one_stage.config.crop_stage is not None or one_stage.refine is not None:
        raise DetectorError(f"{config.weights}: not one-stage weights (they have a second head)")
    if config.stage.top_k > one_stage.config.top_k:
        raise DetectorError(
            f"stage.top_k {config.stage.top_k}: the one-stage weights decode only "
            f"{one_stage.config.top_k} peaks a frame"
        )
    data = YoloDataset(config.data, "train")
    if len(data) == 0:
        raise DatasetError(f"{config.data}: the train split is empty")
    rng = np.random.default_rng(config.seed)
    started = time.perf_counter()
    windows = peak_windows(Detector(one_stage), data, config.stage, config.jitter_windows, rng)
    extracted_s = time.perf_counter() - started
    print(
        json.dumps(
            {
                "windows": len(windows.positive),
                "from_peaks": windows.from_peaks,
                "positive": int(windows.positive.sum()),
                "seconds": round(extracted_s, 1),
            }
        ),
        file=sys.stderr,  # progress, as ``chaser detector train``'s: stdout is the summary
        flush=True,
    )
    net = CropNet(config.stage).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    history = _fit(net, windows, config, precision)
    stage = config.stage.model_copy(update={"first_stage_threshold": one_stage.config.threshold})
    model = CenterNet(one_stage.config.model_copy(update={"crop_stage": stage}))
    model.load_state_dict(one_stage.state_dict(), strict=False)
    assert model.crops is not None
    model.crops.load_state_dict(net.state_dict())
    summary = {
        "windows": len(windows.positive),
        "windows_from_peaks": windows.from_peaks,
        "windows_positive": int(windows.positive.sum()),
        "extract_s": round(extracted_s, 1),
        "train_s": round(time.perf_counter() - started - extracted_s, 1),
        "steps": history["steps"],
        "epoch_losses": history["epoch_losses"],
        "final_terms": history["final"],
        "crop_stage_parameters": count_parameters(net),
        "precision": precision,
    }
    extra = weights_extra(config.weights) | {
        "crops": {"config": config.model_dump(mode="json"), "run": summary}
    }
    save_weights(config.out, model.eval(), extra)
    return summary


def _fit(
    net: CropNet, windows: Windows, config: TrainCropsConfig, precision: Precision
) -> dict[str, Any]:
    """AdamW over a one-cycle schedule, with flips and a brightness gain, the forward pass
    in ``precision``."""
    pixels = torch.from_numpy(windows.pixels).permute(0, 3, 1, 2)
    scales = torch.from_numpy(windows.log_scales)
    positive = torch.from_numpy(windows.positive)
    targets = torch.from_numpy(windows.targets)
    n = len(positive)
    per_epoch = max(n // config.batch, 1)
    steps = per_epoch * config.epochs
    if config.max_steps is not None:
        steps = min(steps, config.max_steps)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        opt, config.lr, total_steps=steps, pct_start=0.15
    )
    generator = torch.Generator().manual_seed(config.seed)
    net.train()
    step, final, epoch_losses = 0, {}, []
    for epoch in range(config.epochs):
        order = torch.randperm(n, generator=generator)
        sums: dict[str, float] = defaultdict(float)
        for b in range(per_epoch):
            if step == steps:
                break
            rows = order[b * config.batch : (b + 1) * config.batch]
            x, t = _augmented(pixels[rows], targets[rows].clone(), config, generator)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                out = net(x, scales[rows])
            terms = crop_loss(out.float(), positive[rows], t, config.box_weight, config.giou_weight)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            opt.step()
            schedule.step()
            step += 1
            for name, value in terms.items():
                sums[name] += float(value.detach())
        done = max(min(per_epoch, step - epoch * per_epoch), 1)
        final = {name: round(value / done, 4) for name, value in sums.items()}
        epoch_losses.append(final["loss"])
        print(json.dumps({"epoch": epoch, "step": step, **final}), file=sys.stderr, flush=True)
        if step == steps:
            break
    net.eval()
    return {"steps": step, "final": final, "epoch_losses": epoch_losses}


def _augmented(
    pixels: torch.Tensor,
    targets: torch.Tensor,
    config: TrainCropsConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows mirrored left to right (boxes with them) and scaled in brightness."""
    x = pixels.float()
    flip = torch.rand(len(x), generator=generator) < config.flip_prob
    x[flip] = x[flip].flip(3)
    mirrored = targets[flip]
    targets[flip] = torch.stack(
        [-mirrored[:, 2], mirrored[:, 1], -mirrored[:, 0], mirrored[:, 3]], dim=1
    )
    low, high = config.brightness
    gain = torch.empty(len(x), 1, 1, 1).uniform_(low, high, generator=generator)
    x = (x * gain).clamp(0.0, 255.0).contiguous(memory_format=torch.channels_last)
    return x, targets


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrainCropsConfig()
    parser.add_argument("--data", type=Path, required=True, help="dataset folder")
    parser.add_argument("--weights", type=Path, required=True, help="one-stage weights")
    parser.add_argument("--out", type=Path, required=True, help="weights file to write")
    parser.add_argument("--epochs", type=int, default=d.epochs)
    parser.add_argument("--batch", type=int, default=d.batch)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--threads", type=int, default=d.threads)
    parser.add_argument("--width", type=int, default=d.stage.width, help="crop-stage channels")
    parser.add_argument(
        "--window",
        type=int,
        default=d.stage.window,
        help="side of a window's own pixels, whatever its side in the frame (a multiple of 8)",
    )
    parser.add_argument(
        "--downsamples",
        type=int,
        choices=[2, 3],
        default=d.stage.downsamples,
        help="stride-2 convs before the crop stage's fully connected layer",
    )
    parser.add_argument(
        "--top-k",
        type=int,
        default=d.stage.top_k,
        help="most peaks of a frame looked at again, in training and at inference",
    )
    parser.add_argument("--jitter-windows", type=int, default=d.jitter_windows)
    add_training_precision_option(parser, d.precision)
    parser.add_argument("--max-steps", type=int, default=None)


def _config_of(args: argparse.Namespace) -> TrainCropsConfig:
    return TrainCropsConfig(
        data=args.data,
        weights=args.weights,
        out=args.out,
        stage=CropStageConfig(
            width=args.width, window=args.window, downsamples=args.downsamples, top_k=args.top_k
        ),
        epochs=args.epochs,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        jitter_windows=args.jitter_windows,
        precision=args.precision,
        max_steps=args.max_steps,
    )


def run(args: argparse.Namespace) -> int:
    try:
        config = _config_of(args)
    except ValueError as exc:  # pydantic's ValidationError among them
        print(f"chaser detector train-crops: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(train_crops(config), indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m detector_service.train_crops", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
