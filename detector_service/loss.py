"""Training targets and losses of the CenterNet-style detector (``detector_service.model``).

Targets follow CenterNet: a Gaussian peak (1.0 at the centre cell, radius from the
box size) in a 1-channel heatmap trained with the penalty-reduced focal loss, and
``log(w), log(h)`` plus the sub-cell offset trained with L1 at the centre cell (or,
with ``regress_area="neighbourhood"``, at the cells around it too).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from detector_service.refine import Box

RegressArea = Literal["centre", "neighbourhood"]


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
    w = weights[cells]
    return ((1.0 - box_giou(pred, true)) * w).sum() / w.sum()


def box_giou(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """``(K,)`` generalised IoU of ``(K, 4)`` boxes ``(x_low, y_low, x_high, y_high)``;
    a predicted box turned inside out counts as empty."""
    lo, hi = torch.maximum(pred[:, :2], true[:, :2]), torch.minimum(pred[:, 2:], true[:, 2:])
    inter = (hi - lo).clamp(min=0).prod(dim=1)
    area_p = (pred[:, 2:] - pred[:, :2]).clamp(min=0).prod(dim=1)
    area_t = (true[:, 2:] - true[:, :2]).prod(dim=1)
    union = area_p + area_t - inter
    hull = (torch.maximum(pred[:, 2:], true[:, 2:]) - torch.minimum(pred[:, :2], true[:, :2])).prod(
        dim=1
    )
    return inter / union.clamp(min=1e-6) - (hull - union) / hull.clamp(min=1e-6)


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
