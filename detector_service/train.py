"""Training and evaluation of the CenterNet-style detector on a YOLO-layout dataset.

Why native sizes: the dataset mixes 640x480, 320x240 and 160x120 frames, and the
service sees them all. The model is fully convolutional, so training batches each hold frames of one
resolution (``ResolutionBatchSampler``) and every frame is seen at the scale it will
be seen at in deployment: no letterbox, no resampling, no box rescaling.

Why crops: larger frames are trained as ``crop``-sized windows that hold the whole
box. A 640x480 frame then costs what a 160x120 one does, yet still shows the model
the larger drones that resolution sees; evaluation always runs on whole frames.

Targets follow CenterNet: a Gaussian peak (1.0 at the centre cell, radius from the
box size) in a 1-channel heatmap trained with the penalty-reduced focal loss, and
``log(w), log(h)`` plus the sub-cell offset trained with L1 at the centre cell only.

``python -m detector_service.train --data DIR --out FILE [--epochs N ...]``
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch.utils.data import DataLoader, Dataset, Sampler, get_worker_info

from detector_service.dataset import read_yolo_labels
from detector_service.model import (
    CenterNet,
    Detection,
    Detector,
    DetectorConfig,
    DetectorError,
    count_parameters,
    load_weights,
    save_weights,
    weights_extra,
)
from detector_service.refine import Box, WindowSampler, projection_loss
from detector_service.schedule import FIT_EVERY_STEPS, OneCycle, fit_to_time

RegressArea = Literal["centre", "neighbourhood"]
DISTANCE_BUCKETS: tuple[tuple[str, float, float], ...] = (
    ("0-10m", 0.0, 10.0),
    ("10-20m", 10.0, 20.0),
    ("20m+", 20.0, math.inf),
)
SIZE_BUCKETS: tuple[tuple[str, float, float], ...] = (
    ("<4px", 0.0, 4.0),
    ("4-8px", 4.0, 8.0),
    ("8-16px", 8.0, 16.0),
    ("16px+", 16.0, math.inf),
)
"""The true box's longer side: at a few pixels one pixel of error is most of the IoU."""
CONTRAST_BUCKETS: tuple[tuple[str, float, float], ...] = (
    ("<3sd", 0.0, 3.0),
    ("3-10sd", 3.0, 10.0),
    ("10sd+", 10.0, math.inf),
)
"""``box_contrast``: below ~3 standard deviations the drone is hard to tell from noise."""
CONTRAST_RING_PX = 3
IOU_HIT = 0.5
"""SPEC §2: a frame counts as detected when the best box overlaps the truth this much."""


class DatasetError(DetectorError):
    """A dataset folder without the YOLO layout and meta this module reads."""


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
        description="keep every train frame in memory once decoded (3 bytes a pixel: "
        "9 GB for the shipped 15 000-frame split, in each loader process), so reading "
        "one after the first epoch is a copy, not a PNG decode",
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
    crop: tuple[int, int] | None = Field(
        (160, 120),
        description="(width, height) training crops of larger frames, placed to hold the "
        "whole box; None trains every frame whole",
    )
    brightness: tuple[float, float] = Field((0.7, 1.3), description="random gain range")
    evaluate_val: bool = Field(True, description="evaluate the val split after training")
    model: DetectorConfig = Field(default_factory=DetectorConfig)


# ---- targets ------------------------------------------------------------------------------


def gaussian_radius(width: float, height: float, min_overlap: float = 0.7) -> float:
    """CenterNet's radius: a centre this far off still gives IoU >= ``min_overlap``."""
    a1, b1 = 1.0, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * a1 * c1)) / 2
    a2, b2 = 4.0, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(b2**2 - 4 * a2 * c2)) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def make_targets(
    boxes: Sequence[Box],
    width: int,
    height: int,
    stride: int = 4,
    regress_area: RegressArea = "centre",
    min_radius: int = 0,
) -> dict[str, torch.Tensor]:
    """Heatmap ``(1,h,w)``, log-size and offset ``(2,h,w)`` and regression weights ``(1,h,w)``.

    ``regress_area="centre"`` trains the box only at each centre cell (CenterNet).
    ``"neighbourhood"`` also trains it at the cells around the centre (the Gaussian's
    cells and at least the 3x3 block), weighted by the Gaussian, with each cell's
    offset measured from that cell: a peak one cell off, common for a drone a few
    pixels wide whose centre sits near a cell edge, then still decodes the right box.
    ``min_radius`` (cells) keeps the Gaussian from shrinking to one cell for tiny boxes,
    so a neighbour of the centre is not punished as a full negative.
    """
    h, w = -(-height // stride), -(-width // stride)
    heat = np.zeros((h, w), dtype=np.float32)
    size = np.zeros((2, h, w), dtype=np.float32)
    offset = np.zeros((2, h, w), dtype=np.float32)
    weight = np.zeros((h, w), dtype=np.float32)
    ys, xs = np.mgrid[0:h, 0:w]
    for x0, y0, x1, y1 in boxes:
        bw, bh = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
        cx, cy = (x0 + x1) / 2.0 / stride, (y0 + y1) / 2.0 / stride
        ix, iy = min(max(int(cx), 0), w - 1), min(max(int(cy), 0), h - 1)
        radius = max(min_radius, int(gaussian_radius(bw / stride, bh / stride)))
        sigma = (2 * radius + 1) / 6.0
        d2 = (xs - ix) ** 2 + (ys - iy) ** 2
        g = np.exp(-d2 / (2 * sigma**2)).astype(np.float32)
        np.maximum(heat, g, out=heat)
        heat[iy, ix] = 1.0
        if regress_area == "centre":
            cells = np.zeros((h, w), dtype=np.float32)
            cells[iy, ix] = 1.0
        else:
            near = np.exp(-d2 / 2.0).astype(np.float32) * (d2 <= 2)  # the 3x3 block
            cells = np.maximum(g * (d2 <= radius**2), near)
            cells[iy, ix] = 1.0
        mine = cells > weight  # where boxes overlap, the nearer centre's box wins
        size[0][mine], size[1][mine] = math.log(bw), math.log(bh)
        offset[0][mine], offset[1][mine] = (cx - xs)[mine], (cy - ys)[mine]
        weight[mine] = cells[mine]
    return {
        "heatmap": torch.from_numpy(heat[None]),
        "size": torch.from_numpy(size),
        "offset": torch.from_numpy(offset),
        "mask": torch.from_numpy(weight[None]),
    }


def _centre_boxes(values: torch.Tensor, stride: int) -> torch.Tensor:
    """(K, 4) of log w, log h, offset x, offset y → boxes in pixels from the cell corner."""
    w = torch.exp(values[:, 0].clamp(max=8.0))
    h = torch.exp(values[:, 1].clamp(max=8.0))
    cx, cy = values[:, 2] * stride, values[:, 3] * stride
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=1)


def giou_loss(
    outputs: torch.Tensor, targets: dict[str, torch.Tensor], stride: int = 4
) -> torch.Tensor:
    """Mean 1 - GIoU of the predicted and true boxes at the trained cells, weighted."""
    weights = targets["mask"][:, 0]
    cells = weights > 0
    if not bool(cells.any()):
        return outputs.sum() * 0.0
    pred = _centre_boxes(outputs[:, 1:5].permute(0, 2, 3, 1)[cells], stride)
    truth = torch.cat([targets["size"], targets["offset"]], dim=1).permute(0, 2, 3, 1)
    true = _centre_boxes(truth[cells], stride)
    lo, hi = torch.maximum(pred[:, :2], true[:, :2]), torch.minimum(pred[:, 2:], true[:, 2:])
    inter = (hi - lo).clamp(min=0).prod(dim=1)
    area_p = (pred[:, 2:] - pred[:, :2]).prod(dim=1)
    area_t = (true[:, 2:] - true[:, :2]).prod(dim=1)
    union = area_p + area_t - inter
    hull = (torch.maximum(pred[:, 2:], true[:, 2:]) - torch.minimum(pred[:, :2], true[:, :2])).prod(
        dim=1
    )
    giou = inter / union.clamp(min=1e-6) - (hull - union) / hull.clamp(min=1e-6)
    w = weights[cells]
    return ((1.0 - giou) * w).sum() / w.sum()


def detection_loss(
    outputs: torch.Tensor,
    targets: dict[str, torch.Tensor],
    size_weight: float = 1.0,
    offset_weight: float = 1.0,
    iou_weight: float = 0.0,
    stride: int = 4,
    negative_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """Penalty-reduced focal loss (alpha 2, beta 4; its background term times
    ``negative_weight``) + L1 at the trained cells (weighted by ``mask``), per positive,
    plus ``iou_weight`` x GIoU at the same cells."""
    pred = torch.sigmoid(outputs[:, 0:1]).clamp(1e-4, 1 - 1e-4)
    gt = targets["heatmap"]
    pos = gt.eq(1.0).float()
    neg_weight = (1 - gt) ** 4
    pos_loss = torch.log(pred) * (1 - pred) ** 2 * pos
    neg_loss = torch.log(1 - pred) * pred**2 * neg_weight * (1 - pos)
    n_pos = pos.sum().clamp(min=1.0)
    heat = -(pos_loss.sum() + negative_weight * neg_loss.sum()) / n_pos
    mask = targets["mask"]
    n_mask = mask.sum().clamp(min=1.0)
    size = (F.l1_loss(outputs[:, 1:3], targets["size"], reduction="none") * mask).sum() / n_mask
    off = (F.l1_loss(outputs[:, 3:5], targets["offset"], reduction="none") * mask).sum() / n_mask
    total = heat + size_weight * size + offset_weight * off
    box = giou_loss(outputs, targets, stride) if iou_weight > 0 else total.new_zeros(())
    total = total + iou_weight * box
    return {"loss": total, "heatmap": heat, "size": size, "offset": off, "giou": box}


# ---- data ---------------------------------------------------------------------------------


def read_meta(root: Path, split: str) -> list[dict[str, Any]]:
    path = root / "meta" / f"{split}.jsonl"
    if not path.is_file():
        raise DatasetError(f"{path}: missing (not a dataset written by detector_service)")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{path}: unreadable image")
    rgb: np.ndarray = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return rgb


class YoloDataset(Dataset[dict[str, torch.Tensor]]):
    """One split of the YOLO layout at native resolution, with targets for the loss.

    Augmentation (when ``augment``): a ``crop``-sized window of larger frames that
    holds the whole box, horizontal flip (boxes mirrored) and a random brightness
    gain, drawn from the dataset's own seeded generator. With ``cache`` every frame is
    decoded once and kept (augmentation never writes into a kept frame); the draws are
    the same either way.
    """

    def __init__(
        self,
        root: Path | str,
        split: str,
        stride: int = 4,
        augment: bool = False,
        flip_prob: float = 0.5,
        brightness: tuple[float, float] = (0.7, 1.3),
        seed: int = 0,
        crop: tuple[int, int] | None = None,
        regress_area: RegressArea = "centre",
        min_radius: int = 0,
        refine: WindowSampler | None = None,
        cache: bool = False,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.records = read_meta(self.root, split)
        self.stride = stride
        self.augment = augment
        self.flip_prob = flip_prob
        self.brightness = brightness
        self.crop = crop if augment else None
        self.regress_area: RegressArea = regress_area
        self.min_radius = min_radius
        self.refine = refine
        self.rng = np.random.default_rng(seed)
        self.frames: dict[int, np.ndarray] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.records)

    def native_resolution(self, index: int) -> tuple[int, int]:
        r = self.records[index]
        return int(r["width"]), int(r["height"])

    def resolution(self, index: int) -> tuple[int, int]:
        """The size this item comes out at (after any crop): what batches group by."""
        width, height = self.native_resolution(index)
        if self.crop is not None and width >= self.crop[0] and height >= self.crop[1]:
            return self.crop
        return width, height

    def boxes(self, index: int) -> list[Box]:
        width, height = self.native_resolution(index)
        stem = Path(self.records[index]["image"]).stem
        label = self.root / "labels" / self.split / f"{stem}.txt"
        return [tuple(b) for b in read_yolo_labels(label, width, height)]  # type: ignore[misc]

    def image(self, index: int) -> np.ndarray:
        """The frame as RGB; with the cache, the kept array (read-only: copy to write)."""
        if self.frames is None:
            return read_rgb(self.root / self.records[index]["image"])
        frame = self.frames.get(index)
        if frame is None:
            frame = read_rgb(self.root / self.records[index]["image"])
            frame.flags.writeable = False
            self.frames[index] = frame
        return frame

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        img, boxes = self.image(index), self.boxes(index)
        if self.crop is not None and self.resolution(index) == self.crop:
            img, boxes = self._random_crop(img, boxes, *self.crop)
        height, width = img.shape[:2]
        if self.augment:
            if self.rng.random() < self.flip_prob:
                img = img[:, ::-1]
                boxes = [(width - x1, y0, width - x0, y1) for x0, y0, x1, y1 in boxes]
            gain = float(self.rng.uniform(*self.brightness))
            img = np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        if not img.flags.writeable:  # a kept frame, not augmented: the tensor gets a copy
            img = img.copy()
        image = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)
        windows = self.refine.sample(boxes, width, height, self.rng) if self.refine else {}
        return {
            "image": image,
            **make_targets(boxes, width, height, self.stride, self.regress_area, self.min_radius),
            **windows,
        }

    def _random_crop(
        self, img: np.ndarray, boxes: list[Box], crop_w: int, crop_h: int
    ) -> tuple[np.ndarray, list[Box]]:
        """A window holding the first box whole (where it fits), boxes shifted into it."""
        height, width = img.shape[:2]
        x_lo, x_hi, y_lo, y_hi = 0, width - crop_w, 0, height - crop_h
        if boxes:
            bx0, by0, bx1, by1 = boxes[0]
            x_lo = max(x_lo, min(x_hi, math.ceil(bx1) - crop_w))
            x_hi = min(x_hi, max(x_lo, math.floor(bx0)))
            y_lo = max(y_lo, min(y_hi, math.ceil(by1) - crop_h))
            y_hi = min(y_hi, max(y_lo, math.floor(by0)))
        x = int(self.rng.integers(x_lo, x_hi + 1))
        y = int(self.rng.integers(y_lo, y_hi + 1))
        kept: list[Box] = []
        for x0, y0, x1, y1 in boxes:
            c = (max(x0 - x, 0.0), max(y0 - y, 0.0), min(x1 - x, crop_w), min(y1 - y, crop_h))
            if c[2] - c[0] >= 1.0 and c[3] - c[1] >= 1.0:
                kept.append(c)
        return img[y : y + crop_h, x : x + crop_w], kept


class ResolutionBatchSampler(Sampler[list[int]]):
    """Shuffled batches that each hold frames of a single resolution."""

    def __init__(self, dataset: YoloDataset, batch_size: int, seed: int = 0) -> None:
        self.groups: dict[tuple[int, int], list[int]] = {}
        for i in range(len(dataset)):
            self.groups.setdefault(dataset.resolution(i), []).append(i)
        self.batch_size = batch_size
        self.rng = np.random.default_rng(seed)

    def _batches(self, shuffle: bool) -> list[list[int]]:
        batches: list[list[int]] = []
        for indices in self.groups.values():
            order = list(self.rng.permutation(indices)) if shuffle else list(indices)
            batches += [
                [int(i) for i in order[k : k + self.batch_size]]
                for k in range(0, len(order), self.batch_size)
            ]
        return batches

    def __iter__(self) -> Iterator[list[int]]:
        batches = self._batches(shuffle=True)
        for b in self.rng.permutation(len(batches)):
            yield batches[int(b)]

    def __len__(self) -> int:
        return sum(-(-len(g) // self.batch_size) for g in self.groups.values())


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
            if steps % FIT_EVERY_STEPS == 0:  # a slow machine ends the cycle early
                schedule.fit(fit_to_time(steps, elapsed, budget_s) or planned)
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
    summary: dict[str, Any] = {
        "out": str(config.out),
        "seed": config.seed,
        "parameters": count_parameters(model),
        "epochs": len(epoch_losses),
        "steps": steps,
        "schedule_steps": schedule.total_steps,
        "stopped_by": stopped,
        "seconds": round(seconds, 2),
        "images_per_s": round(images / seconds, 1) if seconds > 0 else None,
        "epoch_losses": [round(v, 5) for v in epoch_losses],
        "step_losses": [round(v, 5) for v in step_losses],
    }
    run = {
        k: summary[k]
        for k in ("epochs", "steps", "schedule_steps", "stopped_by", "seconds", "images_per_s")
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
        outputs,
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
        logits = model.refine_logits(features, [(n, *origins[n]) for n in keep])
        edge = projection_loss(
            logits, batch["refine_cols"][keep], batch["refine_rows"][keep], valid[keep]
        )
    else:
        edge = losses["loss"].new_zeros(())
    losses["refine"] = edge
    losses["loss"] = losses["loss"] + config.refine_weight * edge
    return losses


# ---- evaluation ---------------------------------------------------------------------------


def iou(a: Box, b: Box) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def relative_edge_errors(found: Box, truth: Box) -> tuple[float, float, float, float]:
    """Each edge's error as a fraction of the true box's width (x) or height (y)."""
    w, h = max(truth[2] - truth[0], 1e-6), max(truth[3] - truth[1], 1e-6)
    return (
        (found[0] - truth[0]) / w,
        (found[1] - truth[1]) / h,
        (found[2] - truth[2]) / w,
        (found[3] - truth[3]) / h,
    )


def box_contrast(image_rgb: np.ndarray, box: Box, ring: int = CONTRAST_RING_PX) -> float:
    """How far the box's most distinct pixel lies from its surroundings, in grey levels
    over the surroundings' standard deviation (at least 1 grey level).

    The surroundings are the pixels within ``ring`` px outside the box. Night, haze,
    noise, blur and a background of the drone's own colour all lower it: the measure
    of how visible the drone is in the frame, which the conditions only suggest.
    """
    grey = image_rgb.astype(np.float32).mean(axis=2)
    height, width = grey.shape
    x0, y0 = max(math.floor(box[0]), 0), max(math.floor(box[1]), 0)
    x1, y1 = min(math.ceil(box[2]), width), min(math.ceil(box[3]), height)
    ox0, oy0 = max(x0 - ring, 0), max(y0 - ring, 0)
    ox1, oy1 = min(x1 + ring, width), min(y1 + ring, height)
    outer = grey[oy0:oy1, ox0:ox1]
    inside = np.zeros(outer.shape, dtype=bool)
    inside[y0 - oy0 : y1 - oy0, x0 - ox0 : x1 - ox0] = True
    around, pixels = outer[~inside], outer[inside]
    if around.size == 0 or pixels.size == 0:
        return 0.0
    return float(np.max(np.abs(pixels - around.mean())) / max(float(around.std()), 1.0))


def _ratio(num: float, den: float) -> float | None:
    return num / den if den > 0 else None


class _Tally:
    """Counts for one group of frames."""

    def __init__(self) -> None:
        self.frames = self.visible = self.hits = 0
        self.tp = self.fp = self.fn = 0
        self.iou_sum = 0.0
        self.edge_errors: list[tuple[float, float, float, float]] = []

    def add(self, truths: list[Box], dets: list[Detection]) -> None:
        self.frames += 1
        # Greedy matching, best confidence first (dets arrive sorted), for P/R.
        unmatched = list(truths)
        for d in dets:
            scores = [iou(d.box(), t) for t in unmatched]
            if scores and max(scores) >= IOU_HIT:
                unmatched.pop(int(np.argmax(scores)))
                self.tp += 1
            else:
                self.fp += 1
        self.fn += len(unmatched)
        if truths:
            # The env takes the best box: the rate and IoU judge the top detection.
            self.visible += 1
            scores = [iou(dets[0].box(), t) for t in truths] if dets else [0.0]
            best = max(scores)
            self.iou_sum += best
            self.hits += best >= IOU_HIT
            if best >= IOU_HIT:
                self.edge_errors.append(
                    relative_edge_errors(dets[0].box(), truths[int(np.argmax(scores))])
                )

    def result(self) -> dict[str, Any]:
        errors = np.asarray(self.edge_errors).reshape(-1)
        return {
            "frames": self.frames,
            "visible_frames": self.visible,
            "precision": _ratio(self.tp, self.tp + self.fp),
            "recall": _ratio(self.tp, self.tp + self.fn),
            "mean_iou": _ratio(self.iou_sum, self.visible),
            "detection_rate": _ratio(self.hits, self.visible),
            "edge_jitter": float(np.sqrt(np.mean(errors**2))) if errors.size else None,
        }


def _bucket(value: float | None, buckets: tuple[tuple[str, float, float], ...]) -> str | None:
    if value is None:
        return None
    for name, lo, hi in buckets:
        if lo <= value < hi:
            return name
    return None


def evaluate(
    weights: Path | str,
    dataset_dir: Path | str,
    split: str = "test",
    threshold: float | None = None,
    threads: int | None = None,
    edge_head: bool = True,
) -> dict[str, Any]:
    """Precision, recall, mean IoU and detection rate on one split, with breakdowns
    (the boxes snapped by the weights' edge head unless ``edge_head`` is False).

    * precision / recall: every detection above the threshold, greedily matched at
      IoU >= 0.5 (a split with no detections has precision ``None``);
    * mean_iou / detection_rate: over frames where the intruder is visible, the IoU of
      the most confident box (0 when none) and the share with IoU >= 0.5 (SPEC §2);
    * ``edge_jitter``: over detected frames, the RMS error of the best box's edges as
      a fraction of the true box's size (what ``OracleNoise.edge_jitter`` mimics);
    * ``by_box_size`` (the true box's longer side: under 4, 4-8, 8-16, 16+ px),
      ``by_contrast`` (``box_contrast`` of the first true box: under 3, 3-10, 10+ sd),
      ``by_distance`` (0-10, 10-20, 20+ m) and ``by_condition`` (fog / clear,
      night / day, textured / plain ground and walls) and ``by_resolution`` (WxH),
      each with the same keys;
      ``negative_false_alarm_rate`` is the share of empty frames with any box;
    * ``vs_hull``: the same scores against the oracle's hull boxes (``hull_box_px`` in
      the meta) instead of the labels, overall and by resolution: what the sim's
      ``detector`` mode compares against, where the labels are the drone's pixels.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    root = Path(dataset_dir)
    data = YoloDataset(root, split)
    detector = Detector(load_weights(weights), refine=edge_head)
    overall = _Tally()
    by_distance = {name: _Tally() for name, _, _ in DISTANCE_BUCKETS}
    by_box_size = {name: _Tally() for name, _, _ in SIZE_BUCKETS}
    by_contrast = {name: _Tally() for name, _, _ in CONTRAST_BUCKETS}
    by_condition = {
        name: _Tally() for name in ("fog", "clear", "night", "day", "textured", "plain")
    }
    by_resolution: dict[str, _Tally] = {}
    hull_overall = _Tally()
    hull_by_resolution: dict[str, _Tally] = {}
    negatives = false_alarms = 0
    start = time.perf_counter()
    for i, record in enumerate(data.records):
        truths = data.boxes(i)
        image = data.image(i)
        dets = detector.detect(image, threshold)
        overall.add(truths, dets)
        bucket = _bucket(record.get("distance_m"), DISTANCE_BUCKETS) if truths else None
        if bucket is not None:
            by_distance[bucket].add(truths, dets)
        if truths:
            longest = max(max(t[2] - t[0], t[3] - t[1]) for t in truths)
            size_bucket = _bucket(longest, SIZE_BUCKETS)
            assert size_bucket is not None  # the buckets cover 0..inf
            by_box_size[size_bucket].add(truths, dets)
            contrast_bucket = _bucket(box_contrast(image, truths[0]), CONTRAST_BUCKETS)
            assert contrast_bucket is not None
            by_contrast[contrast_bucket].add(truths, dets)
        by_condition["fog" if record.get("fog") else "clear"].add(truths, dets)
        by_condition["night" if record.get("night") else "day"].add(truths, dets)
        by_condition["textured" if record.get("textured") else "plain"].add(truths, dets)
        size = f"{record['width']}x{record['height']}"
        by_resolution.setdefault(size, _Tally()).add(truths, dets)
        hull = record.get("hull_box_px")
        hull_truths = [tuple(hull)] if hull is not None else []
        hull_overall.add(hull_truths, dets)
        hull_by_resolution.setdefault(size, _Tally()).add(hull_truths, dets)
        if not truths:
            negatives += 1
            false_alarms += bool(dets)
    seconds = time.perf_counter() - start
    return {
        "split": split,
        "threshold": detector.config.threshold if threshold is None else threshold,
        **overall.result(),
        "negative_frames": negatives,
        "negative_false_alarm_rate": _ratio(false_alarms, negatives),
        "by_distance": {k: v.result() for k, v in by_distance.items()},
        "by_box_size": {k: v.result() for k, v in by_box_size.items()},
        "by_contrast": {k: v.result() for k, v in by_contrast.items()},
        "by_condition": {k: v.result() for k, v in by_condition.items()},
        "by_resolution": {k: v.result() for k, v in sorted(by_resolution.items())},
        "vs_hull": {
            **hull_overall.result(),
            "by_resolution": {k: v.result() for k, v in sorted(hull_by_resolution.items())},
        },
        "ms_per_frame": round(1000 * seconds / max(len(data), 1), 3),
    }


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
        help="keep decoded train frames in memory (9 GB for the shipped data)",
    )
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
    parser.add_argument("--init", type=Path, default=None, help="fine-tune these weights")
    parser.add_argument("--eval-split", default="test", help="split evaluated after training")


def _channels(text: str) -> tuple[int, int, int, int]:
    """``--channels``: four comma-separated positive widths."""
    try:
        widths = tuple(int(v) for v in text.split(","))
    except ValueError as error:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected four integers, e.g. 8,16,48,96"
        ) from error
    if len(widths) != 4 or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected four positive widths")
    return widths[0], widths[1], widths[2], widths[3]


def _architecture(
    init: Path | None,
    refine_channels: int | None,
    channels: tuple[int, int, int, int] | None = None,
) -> DetectorConfig:
    """The ``init`` weights' architecture (the default without), with what was asked for.

    A width that differs from ``init``'s is refused by the loading, not here.
    """
    config = load_weights(init).config if init is not None else DetectorConfig()
    update: dict[str, Any] = {}
    if refine_channels is not None:
        update["refine_channels"] = refine_channels
    if channels is not None:
        update["channels"] = channels
    return config.model_copy(update=update) if update else config


def run(args: argparse.Namespace) -> int:
    config = TrainDetectorConfig(
        data=args.data,
        out=args.out,
        epochs=args.epochs,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        workers=args.workers,
        cache_frames=args.cache_frames,
        max_minutes=args.max_minutes,
        max_steps=args.max_steps,
        iou_weight=args.iou_weight,
        regress_area=args.regress_area,
        min_radius=args.min_radius,
        negative_weight=args.negative_weight,
        refine_weight=args.refine_weight,
        freeze_detector=args.freeze_detector,
        init=args.init,
        model=_architecture(args.init, args.refine_channels, args.channels),
        evaluate_val=args.eval_split != "val",  # evaluated below, not twice
    )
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
