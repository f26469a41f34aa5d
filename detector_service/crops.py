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
        return self


NEAR_MARGIN_PX = 2.0
"""A peak whose centre lies in a drone's box grown by this margin is that drone's:
what the crop stage learns to score 1. Measured with the shipped one-stage weights,
95.5 % of the test split's drones have such a peak among the five best."""


def window_sides(config: CropStageConfig, sizes: np.ndarray) -> np.ndarray:
    """The window side (frame pixels) for peaks whose boxes' longer sides are ``sizes``."""
    sides = np.round(config.side_scale * np.nan_to_num(sizes, nan=0.0))
    return np.clip(sides, config.min_side, config.max_side).astype(np.float32)


def log_scales(sides: np.ndarray, window: int) -> np.ndarray:
    """What the crop stage is told of each window's scale: the log of frame pixels per
    window pixel (0 at full resolution, negative where a window is finer than the frame)."""
    return np.log(sides / window).astype(np.float32)


def crop_windows(
    image: np.ndarray, centres: np.ndarray, sides: np.ndarray, window: int
) -> np.ndarray:
    """``(K, window, window, 3)`` uint8: the frame resampled over each window.

    Bilinear, with the frame's edge pixels repeated beyond it; a window over twice
    ``window`` on a side is taken from the frame shrunk by pixel areas first, since
    bilinear sampling alone would alias its fine texture into noise.
    """
    out = np.empty((len(centres), window, window, 3), dtype=np.uint8)
    for k, ((cx, cy), side) in enumerate(zip(centres.tolist(), sides.tolist(), strict=True)):
        source, shrink = image, 1.0
        if side > 2 * window:
            shrink = 2 * window / side
            source = cv2.resize(image, None, fx=shrink, fy=shrink, interpolation=cv2.INTER_AREA)
        scale = window / side / shrink  # window pixels per source pixel
        # Window pixel u's centre (u + 0.5) is source edge coordinate cx*shrink +
        # (u + 0.5 - window/2) / scale, and OpenCV puts pixel centres on integers.
        matrix = np.array(
            [
                [scale, 0.0, scale * (0.5 - cx * shrink) + window / 2 - 0.5],
                [0.0, scale, scale * (0.5 - cy * shrink) + window / 2 - 0.5],
            ],
            dtype=np.float64,
        )
        cv2.warpAffine(
            source,
            matrix,
            (window, window),
            dst=out[k],
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return out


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
