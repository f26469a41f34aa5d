"""One split of a YOLO-layout dataset, as the detector's training and evaluation read it.

Why native sizes: the dataset mixes 640x480, 320x240 and 160x120 frames, and the
service sees them all. The model is fully convolutional, so training batches each hold
frames of one resolution (``ResolutionBatchSampler``) and every frame is seen at the
scale it will be seen at in deployment: no letterbox, no resampling, no box rescaling.

Why crops: larger frames are trained as ``crop``-sized windows that hold the whole
box. A 640x480 frame then costs what a 160x120 one does, yet still shows the model
the larger drones that resolution sees; evaluation always reads whole frames.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from detector_service.dataset import read_yolo_labels
from detector_service.loss import RegressArea, make_targets
from detector_service.model import DetectorError
from detector_service.refine import Box, WindowSampler


class DatasetError(DetectorError):
    """A dataset folder without the YOLO layout and meta this module reads."""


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
            return self._read_record(index)
        frame = self.frames.get(index)
        if frame is None:
            frame = self._read_record(index)
            frame.flags.writeable = False
            self.frames[index] = frame
        return frame

    def preload(self, threads: int = 1) -> None:
        """Decode every frame into the cache now, ``threads`` at a time.

        Why before training: a training clock that saw the first epoch decode at a
        quarter of the later epochs' speed would fit the learning-rate cycle to the
        slow epoch (see ``schedule``), and the run would then depend on the machine.
        OpenCV's decoder releases the GIL, so threads overlap.
        """
        if self.frames is None:
            raise DatasetError(f"{self.root} ({self.split}): preload needs cache=True")
        missing = [i for i in range(len(self)) if i not in self.frames]
        with ThreadPoolExecutor(max_workers=threads) as pool:
            for i, frame in zip(missing, pool.map(self._read_record, missing), strict=True):
                frame.flags.writeable = False
                self.frames[i] = frame

    def _read_record(self, index: int) -> np.ndarray:
        return read_rgb(self.root / self.records[index]["image"])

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
