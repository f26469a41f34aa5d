"""The edge head's geometry: pixel windows around a box, their targets, and the box back.

Why a second head: the stride-4 map regresses a box to within about a pixel, but a
drone 20 m away is 2-5 px tall, where one pixel of error halves the IoU; and the
labels are the box of the drone's own pixels, so their edges sit on whole pixels.
The edge head scores every pixel of a small window around a box, at full resolution,
for "the drone covers this pixel". Its largest score along each column says whether
that column lies inside the box (and each row's, for rows): the box is the run of
inside columns and rows, on whole pixels. Training needs no masks: the column and row
targets follow from the label box alone (the projection loss of box-supervised
segmentation, e.g. BoxInst, Tian et al. 2021).

A window is ``win x win`` pixels with an integer top-left corner ``(x0, y0)`` in the
input image; it may overhang the image by up to half its side (padding reads as zero).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

Box = tuple[float, float, float, float]
"""``(x_low, y_low, x_high, y_high)`` in input pixels."""


def window_origin(cx: float, cy: float, win: int, width: int, height: int) -> tuple[int, int]:
    """The corner of the window centred (to a pixel) on ``(cx, cy)``, at most half off."""
    x0 = math.floor(cx) - win // 2
    y0 = math.floor(cy) - win // 2
    x0 = min(max(x0, -(win // 2)), width - win // 2)
    y0 = min(max(y0, -(win // 2)), height - win // 2)
    return x0, y0


def _take(fmap: torch.Tensor, n: int, top: int, left: int, rows: int, cols: int) -> torch.Tensor:
    """``(1, C, rows, cols)`` of ``fmap[n]`` from ``(top, left)``, zero beyond its edges."""
    height, width = fmap.shape[2], fmap.shape[3]
    y0, x0 = max(top, 0), max(left, 0)
    y1, x1 = min(top + rows, height), min(left + cols, width)
    part = fmap[n : n + 1, :, y0:y1, x0:x1]
    if (y0 - top, x0 - left, top + rows - y1, left + cols - x1) == (0, 0, 0, 0):
        return part
    if y1 <= y0 or x1 <= x0:
        return fmap.new_zeros((1, fmap.shape[1], rows, cols))
    return F.pad(part, (x0 - left, left + cols - x1, y0 - top, top + rows - y1))


def crop_window(
    fmap: torch.Tensor, stride: int, n: int, x0: int, y0: int, win: int
) -> torch.Tensor:
    """``(C, win, win)``: the stride-``stride`` map ``fmap[n]`` resampled at full
    resolution over the window at ``(x0, y0)``; zero where the window leaves the map.

    Bilinear (align_corners=False) puts full-resolution pixel ``p`` at map coordinate
    ``(p + 0.5) / stride - 0.5``; upsampling only the cells around the window, with a
    cell to spare on each side, gives the same values as upsampling the whole map.
    """
    if stride == 1:
        return _take(fmap, n, y0, x0, win, win)[0]
    a, b = x0 // stride - 1, y0 // stride - 1
    cells = win // stride + 3
    crop = _take(fmap, n, b, a, cells, cells)
    up = F.interpolate(crop, scale_factor=float(stride), mode="bilinear", align_corners=False)
    ox, oy = x0 - a * stride, y0 - b * stride
    return up[0, :, oy : oy + win, ox : ox + win]


def projection_targets(box: Box, x0: int, y0: int, win: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per column and per row of the window: 1 where its pixel centres lie inside ``box``."""
    centres = torch.arange(win, dtype=torch.float32) + 0.5
    xs, ys = centres + x0, centres + y0
    cols = ((xs >= box[0]) & (xs < box[2])).float()
    rows = ((ys >= box[1]) & (ys < box[3])).float()
    return cols, rows


def projection_loss(
    logits: torch.Tensor, cols: torch.Tensor, rows: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """Binary cross-entropy of each column's and row's largest logit, over valid windows.

    ``logits`` is ``(K, win, win)`` (rows, columns); ``cols``/``rows`` ``(K, win)``;
    ``valid`` ``(K,)`` of 0/1 (a frame without a small enough box has no window).
    """
    col_logits = logits.amax(dim=1)
    row_logits = logits.amax(dim=2)
    per_window = F.binary_cross_entropy_with_logits(col_logits, cols, reduction="none").mean(
        dim=1
    ) + F.binary_cross_entropy_with_logits(row_logits, rows, reduction="none").mean(dim=1)
    return (per_window * valid).sum() / valid.sum().clamp(min=1.0)


def _runs(inside: list[bool]) -> list[tuple[int, int]]:
    """``[start, end)`` of each run of True."""
    runs: list[tuple[int, int]] = []
    start = None
    for i, flag in enumerate([*inside, False]):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            runs.append((start, i))
            start = None
    return runs


def _best_run(runs: list[tuple[int, int]], lo: float, hi: float) -> tuple[int, int] | None:
    """The run that overlaps ``[lo, hi)`` most (nearest to its middle when none does)."""
    if not runs:
        return None
    middle = (lo + hi) / 2.0

    def score(run: tuple[int, int]) -> tuple[float, float]:
        overlap = max(0.0, min(hi, run[1]) - max(lo, run[0]))
        distance = abs((run[0] + run[1]) / 2.0 - middle)
        return (overlap, -distance)

    return max(runs, key=score)


def box_from_logits(logits: torch.Tensor, x0: int, y0: int, prior: Box) -> Box | None:
    """The box of the inside columns and rows of one window's ``(win, win)`` logits.

    Of several runs, the one that overlaps the regressed ``prior`` box most; ``None``
    when no column or no row is inside (the caller keeps the regressed box).
    """
    cols = (logits.amax(dim=0) > 0).tolist()
    rows = (logits.amax(dim=1) > 0).tolist()
    col = _best_run(_runs(cols), prior[0] - x0, prior[2] - x0)
    row = _best_run(_runs(rows), prior[1] - y0, prior[3] - y0)
    if col is None or row is None:
        return None
    return (float(x0 + col[0]), float(y0 + row[0]), float(x0 + col[1]), float(y0 + row[1]))


@dataclass(frozen=True, slots=True)
class WindowSampler:
    """Training windows: one per frame, around its first box that is small enough.

    The window's centre is the box's, moved by up to ``jitter`` pixels each way, the
    way the regressed centre the window is placed on at inference misses the truth.
    """

    win: int
    max_size: float
    jitter: int

    def sample(
        self, boxes: Sequence[Box], width: int, height: int, rng: np.random.Generator
    ) -> dict[str, torch.Tensor]:
        """``refine_origin`` (2,), ``refine_cols``/``refine_rows`` (win,), ``refine_valid``."""
        small = [b for b in boxes if max(b[2] - b[0], b[3] - b[1]) <= self.max_size]
        if not small:
            zeros = torch.zeros(self.win)
            return {
                "refine_origin": torch.zeros(2, dtype=torch.long),
                "refine_cols": zeros,
                "refine_rows": zeros.clone(),
                "refine_valid": torch.tensor(0.0),
            }
        box = small[0]
        shift = rng.integers(-self.jitter, self.jitter + 1, size=2)
        cx = (box[0] + box[2]) / 2.0 + float(shift[0])
        cy = (box[1] + box[3]) / 2.0 + float(shift[1])
        x0, y0 = window_origin(cx, cy, self.win, width, height)
        cols, rows = projection_targets(box, x0, y0, self.win)
        return {
            "refine_origin": torch.tensor([x0, y0], dtype=torch.long),
            "refine_cols": cols,
            "refine_rows": rows,
            "refine_valid": torch.tensor(1.0),
        }
