"""The crop stage's geometry: a window around each peak, its targets, and the box back.

Why a second stage: the one-stage network puts a peak near 95 % of the drones (its
five best peaks, measured on the card's test split) but boxes only 80 % of them at
IoU 0.5 above its threshold. Most of the gap is boxes of a few pixels that miss by a
pixel, and faint drones whose peak is too cool. A second, small network looks again at
each peak through a window of the frame at full resolution (or finer: a window is
resampled to ``window`` pixels whatever its side), says whether a drone is centred in
it and where its edges are. Windows are scaled to the peak's box, so one network sees
a 3 px and a 60 px drone at about the same size in its input.

Coordinates are the labels': pixel ``i`` spans ``[i, i + 1)``, so a box edge on a
whole number lies between two pixels. A window is given by its centre ``(cx, cy)`` and
its side in frame pixels; its own pixels are ``window`` to a side. Boxes are regressed
in window pixels from the window's centre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveInt, model_validator

from detector_service.refine import Box


class CropStageConfig(BaseModel):
    """The crop stage's architecture and windows; saved inside the weights file."""

    model_config = ConfigDict(extra="forbid")

    width: PositiveInt = Field(24, description="channels at full window resolution (2x, 64 below)")
    window: int = Field(32, ge=8, multiple_of=4, description="side of a window's own pixels")
    downsamples: int = Field(
        2,
        ge=2,
        le=3,
        description="stride-2 convs before the fully connected layer: 3 flattens a map a "
        "quarter the size, for a layer a quarter the parameters",
    )
    side_scale: float = Field(
        3.0, gt=1.0, description="a window's side in frame pixels, over the peak box's longer side"
    )
    min_side: float = Field(16.0, gt=0.0, description="smallest window side, frame pixels")
    max_side: float = Field(256.0, gt=0.0, description="largest window side, frame pixels")
    top_k: PositiveInt = Field(5, description="most peaks of a frame looked at again")
    first_stage_threshold: float | None = Field(
        None,
        gt=0.0,
        lt=1.0,
        description="the one-stage weights' own default threshold: the default with the "
        "crop stage switched off (the model's threshold is for both stages)",
    )

    @model_validator(mode="after")
    def _sides_ordered(self) -> CropStageConfig:
        if self.min_side > self.max_side:
            raise ValueError(f"min_side {self.min_side} is over max_side {self.max_side}")
        if self.window % 2**self.downsamples:
            raise ValueError(
                f"window {self.window} does not halve {self.downsamples} times to whole pixels"
            )
        return self


NEAR_MARGIN_PX = 2.0
"""A peak whose centre lies in a drone's box grown by this margin is that drone's:
what the crop stage learns to score 1. Measured with the shipped one-stage weights,
95.5 % of the test split's drones have such a peak among the five best."""


def window_sides(config: CropStageConfig, sizes: np.ndarray) -> np.ndarray:
    """The window side (frame pixels) for peaks whose boxes' longer sides are ``sizes``."""
    sides = np.round(config.side_scale * np.nan_to_num(sizes, nan=0.0))
    return np.clip(sides, config.min_side, config.max_side).astype(np.float32)


def peak_windows_geometry(
    config: CropStageConfig, boxes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The centres ``(K, 2)`` and sides ``(K,)`` of the windows over peaks whose boxes
    are ``boxes`` ``(K, 4)``: one place for training and inference, so the crop stage is
    shown the windows it learnt on."""
    centres = (boxes[:, :2] + boxes[:, 2:]) / 2.0
    return centres, window_sides(config, np.max(boxes[:, 2:] - boxes[:, :2], axis=1))


def log_scales(sides: np.ndarray, window: int) -> np.ndarray:
    """What the crop stage is told of each window's scale: the log of frame pixels per
    window pixel (0 at full resolution, negative where a window is finer than the frame)."""
    return np.log(sides / window).astype(np.float32)


def crop_windows(
    image: np.ndarray, centres: np.ndarray, sides: np.ndarray, window: int
) -> np.ndarray:
    """``(K, window, window, 3)`` uint8: the frame resampled over each window.

    Bilinear, with the frame's edge pixels repeated beyond it; a window over twice
    ``window`` on a side is taken from its region of the frame shrunk by pixel areas
    first, since bilinear sampling alone would alias its fine texture into noise.
    """
    out = np.empty((len(centres), window, window, 3), dtype=np.uint8)
    for k, ((cx, cy), side) in enumerate(zip(centres.tolist(), sides.tolist(), strict=True)):
        source, x0, y0, fx, fy = image, 0, 0, 1.0, 1.0
        if side > 2 * window:
            source, x0, y0, fx, fy = _shrunk_region(image, cx, cy, side, 2 * window / side)
        step = side / window  # frame pixels per window pixel
        # Window pixel u's centre (u + 0.5) lies at frame coordinate cx + (u + 0.5 -
        # window / 2) * step, which is (x - x0) * fx in the source, whose pixel
        # centres OpenCV puts on whole numbers: the map from window to source.
        matrix = np.array(
            [
                [step * fx, 0.0, (cx - x0 + (0.5 - window / 2) * step) * fx - 0.5],
                [0.0, step * fy, (cy - y0 + (0.5 - window / 2) * step) * fy - 0.5],
            ],
            dtype=np.float64,
        )
        cv2.warpAffine(
            source,
            matrix,
            (window, window),
            dst=out[k],
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return out


def _shrunk_region(
    image: np.ndarray, cx: float, cy: float, side: float, shrink: float
) -> tuple[np.ndarray, int, int, float, float]:
    """The frame's pixels under a window, and two shrunk pixels beyond it, shrunk by
    ``shrink`` by pixel areas: ``(pixels, x0, y0, fx, fy)``, the region's first frame
    pixel and the scales its whole-pixel size gives.

    Only the region: shrinking the whole 640x480 frame took 0.6-0.7 ms a window, ten to
    twenty times the region's (docs/detector-experiments.md).
    """
    height, width = image.shape[:2]
    reach = side / 2 + 2 / shrink
    x0 = min(max(0, math.floor(cx - reach)), width - 1)
    y0 = min(max(0, math.floor(cy - reach)), height - 1)
    x1 = max(min(width, math.ceil(cx + reach)), x0 + 1)
    y1 = max(min(height, math.ceil(cy + reach)), y0 + 1)
    size = (max(1, round((x1 - x0) * shrink)), max(1, round((y1 - y0) * shrink)))
    pixels = cv2.resize(image[y0:y1, x0:x1], size, interpolation=cv2.INTER_AREA)
    return pixels, x0, y0, size[0] / (x1 - x0), size[1] / (y1 - y0)


def window_targets(
    boxes: Sequence[Box], centres: np.ndarray, sides: np.ndarray, window: int
) -> tuple[np.ndarray, np.ndarray]:
    """Which windows hold a drone (``(K,)`` bool) and its box in window pixels from the
    window's centre (``(K, 4)``, zero for the others): the crop stage's targets.

    A window is a drone's when its centre lies in that drone's box grown by
    ``NEAR_MARGIN_PX``; with several such drones, the first.
    """
    positive = np.zeros(len(centres), dtype=bool)
    targets = np.zeros((len(centres), 4), dtype=np.float32)
    for k, ((cx, cy), side) in enumerate(zip(centres.tolist(), sides.tolist(), strict=True)):
        for x0, y0, x1, y1 in boxes:
            m = NEAR_MARGIN_PX
            if x0 - m <= cx <= x1 + m and y0 - m <= cy <= y1 + m:
                positive[k] = True
                scale = window / side
                targets[k] = (
                    (x0 - cx) * scale,
                    (y0 - cy) * scale,
                    (x1 - cx) * scale,
                    (y1 - cy) * scale,
                )
                break
    return positive, targets


def boxes_from_window(
    regressed: np.ndarray, centres: np.ndarray, sides: np.ndarray, window: int
) -> np.ndarray:
    """``(K, 4)`` boxes in frame pixels from the crop stage's ``(K, 4)`` window boxes."""
    scale = (sides / window)[:, None]
    return np.concatenate([centres, centres], axis=1) + regressed * scale
