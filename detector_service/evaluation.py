"""How well a detector's weights find the drone on one split: SPEC §2's detection rate,
precision, recall and mean IoU, with the breakdowns of the model card."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from detector_service.data import YoloDataset
from detector_service.model import Detection, Detector, load_weights
from detector_service.refine import Box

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


CONDITIONS = (
    ("fog", "fog", "clear"),
    ("night", "night", "day"),
    ("textured", "textured", "plain"),
    ("blur", "blurred", "sharp"),
    ("jpeg_quality", "jpeg", "raw"),
)
"""``by_condition``'s pairs of buckets: the meta field that sorts a frame, and the
bucket's name when it is set and when not."""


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
      night / day, textured / plain ground and walls, motion-blurred / sharp, JPEG /
      raw) and ``by_resolution`` (WxH),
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
    by_condition = {name: _Tally() for _, yes, no in CONDITIONS for name in (yes, no)}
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
        for field, yes, no in CONDITIONS:
            by_condition[yes if record.get(field) else no].add(truths, dets)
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
