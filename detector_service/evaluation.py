"""How well a detector's weights find the drone on one split: SPEC §2's detection rate,
precision, recall and mean IoU, with the breakdowns of the model card.

``chaser detector evaluate --data D [--weights W] [--split test] [--threshold T]``
prints the whole report as JSON: every figure of the card and the detector's tables
(the README, docs/detector.md) comes from it (or from the card, which calls ``evaluate``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, get_args

import numpy as np
import torch

from detector_service.cpu import RequestedPrecision
from detector_service.data import YoloDataset
from detector_service.model import Detection, Detector, DetectorError, load_weights
from detector_service.onnx_graphs import RuntimeUnavailable
from detector_service.refine import Box
from detector_service.settings import DEFAULT_WEIGHTS
from shared_schemas.detector import RequestedRuntime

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
    ("below", "below", "level"),
)
"""``by_condition``'s pairs of buckets: the meta field that sorts a frame, and the
bucket's name when it is set and when not (``below``: an episode that spawned the
intruder under the chaser, ``DatasetConfig.below_prob``; data without the field is
all ``level``)."""
IMPAIRMENTS = ("fog", "night", "blur", "jpeg_quality")
UNIMPAIRED = "unimpaired"
"""``by_condition``'s bucket of frames with none of ``IMPAIRMENTS``: clear daylight, a
still camera and raw pixels, the nearest this data comes to a benign test set."""

MISS_KINDS = ("found", "misfit", "elsewhere", "below_threshold", "no_box")
"""What became of a visible drone (``miss_kind``), each pointing at a different fix:
found; boxed on the drone but at IoU under 0.5 (localisation); a box elsewhere outranks
it (a false alarm wins); boxed well but below the threshold (confidence); and none of the
decoded peaks, even below the threshold, so much as touches it (the drone is not seen)."""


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


def miss_kind(truths: list[Box], dets: list[Detection], candidates: list[Detection]) -> str:
    """One of ``MISS_KINDS`` for a frame with a drone: ``dets`` are the boxes above the
    threshold, ``candidates`` every decoded peak (the ``top_k`` best, at any
    confidence), both best first.

    The env takes the best box above the threshold, so that box decides the frame;
    when there is none, the most confident candidate touching the drone says whether a
    lower threshold would have found it.
    """

    def best_iou(d: Detection) -> float:
        return max(iou(d.box(), t) for t in truths)

    if dets:
        score = best_iou(dets[0])
        return "found" if score >= IOU_HIT else "misfit" if score > 0.0 else "elsewhere"
    touching = [score for score in map(best_iou, candidates) if score > 0.0]
    if not touching:
        return "no_box"
    return "below_threshold" if touching[0] >= IOU_HIT else "misfit"


def _ratio(num: float, den: float) -> float | None:
    return num / den if den > 0 else None


class _Tally:
    """Counts for one group of frames."""

    def __init__(self) -> None:
        self.frames = self.visible = self.hits = 0
        self.tp = self.fp = self.fn = 0
        self.iou_sum = 0.0
        self.edge_errors: list[tuple[float, float, float, float]] = []
        self.misses = dict.fromkeys(MISS_KINDS, 0)

    def add(self, truths: list[Box], dets: list[Detection], candidates: list[Detection]) -> None:
        """One frame: its true boxes, its boxes above the threshold, every decoded peak."""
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
            self.misses[miss_kind(truths, dets, candidates)] += 1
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
            "misses": dict(self.misses),
            "edge_jitter": float(np.sqrt(np.mean(errors**2))) if errors.size else None,
        }


def bucket_of(value: float | None, buckets: tuple[tuple[str, float, float], ...]) -> str | None:
    """The name of the ``(name, low, high)`` bucket holding ``value`` (low <= value < high)."""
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
    *,
    threshold: float | None = None,
    threads: int | None = None,
    edge_head: bool = True,
    crop_stage: bool = True,
    precision: RequestedPrecision = "auto",
    runtime: RequestedRuntime = "auto",
) -> dict[str, Any]:
    """Precision, recall, mean IoU and detection rate on one split, with breakdowns
    (the boxes snapped by the weights' edge head unless ``edge_head`` is False, and
    looked at again by their crop stage unless ``crop_stage`` is False), in
    ``precision``'s arithmetic on ``runtime`` (``Detector``; ``inference_precision``
    and ``inference_runtime`` say which ran). Everything after ``split`` is by name: a
    threshold and a thread count are both numbers, and one passed for the other
    scores a run nobody asked for.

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
      raw, below / level (the intruder spawned under the chaser or near the
      horizon), and ``unimpaired``: none of fog, night, blur, JPEG) and
      ``by_resolution`` (WxH), each with the same keys;
      ``negative_false_alarm_rate`` is the share of empty frames with any box;
    * ``misses``: the visible frames counted by ``miss_kind``, ``found`` among them
      (so ``found`` over ``visible_frames`` is the detection rate), in every breakdown;
    * ``vs_hull``: the same scores against the oracle's hull boxes (``hull_box_px`` in
      the meta) instead of the labels, overall and by resolution: what the sim's
      ``detector`` mode compares against, where the labels are the drone's pixels.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    root = Path(dataset_dir)
    data = YoloDataset(root, split)
    detector = Detector(
        load_weights(weights),
        refine=edge_head,
        crop_stage=crop_stage,
        precision=precision,
        runtime=runtime,
    )
    overall = _Tally()
    by_distance = {name: _Tally() for name, _, _ in DISTANCE_BUCKETS}
    by_box_size = {name: _Tally() for name, _, _ in SIZE_BUCKETS}
    by_contrast = {name: _Tally() for name, _, _ in CONTRAST_BUCKETS}
    by_condition = {name: _Tally() for _, yes, no in CONDITIONS for name in (yes, no)}
    by_condition[UNIMPAIRED] = _Tally()
    by_resolution: dict[str, _Tally] = {}
    hull_overall = _Tally()
    hull_by_resolution: dict[str, _Tally] = {}
    negatives = false_alarms = 0
    cutoff = detector.default_threshold if threshold is None else threshold
    start = time.perf_counter()
    for i, record in enumerate(data.records):
        truths = data.boxes(i)
        image = data.image(i)
        # Every decoded peak once; those reaching the cutoff are what detect(image, cutoff)
        # returns (the same comparison, the same order).
        candidates = detector.detect(image, 0.0)
        dets = [d for d in candidates if d.confidence >= cutoff]
        overall.add(truths, dets, candidates)
        bucket = bucket_of(record.get("distance_m"), DISTANCE_BUCKETS) if truths else None
        if bucket is not None:
            by_distance[bucket].add(truths, dets, candidates)
        if truths:
            longest = max(max(t[2] - t[0], t[3] - t[1]) for t in truths)
            size_bucket = bucket_of(longest, SIZE_BUCKETS)
            assert size_bucket is not None  # the buckets cover 0..inf
            by_box_size[size_bucket].add(truths, dets, candidates)
            contrast_bucket = bucket_of(box_contrast(image, truths[0]), CONTRAST_BUCKETS)
            assert contrast_bucket is not None
            by_contrast[contrast_bucket].add(truths, dets, candidates)
        for field, yes, no in CONDITIONS:
            by_condition[yes if record.get(field) else no].add(truths, dets, candidates)
        if not any(record.get(field) for field in IMPAIRMENTS):
            by_condition[UNIMPAIRED].add(truths, dets, candidates)
        size = f"{record['width']}x{record['height']}"
        by_resolution.setdefault(size, _Tally()).add(truths, dets, candidates)
        hull = record.get("hull_box_px")
        hull_truths = [tuple(hull)] if hull is not None else []
        hull_overall.add(hull_truths, dets, candidates)
        hull_by_resolution.setdefault(size, _Tally()).add(hull_truths, dets, candidates)
        if not truths:
            negatives += 1
            false_alarms += bool(dets)
    seconds = time.perf_counter() - start
    return {
        "split": split,
        "threshold": cutoff,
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
        "inference_precision": detector.precision,
        "inference_runtime": detector.runtime,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``chaser detector evaluate`` (and ``python -m detector_service.evaluation``)."""
    parser.add_argument("--data", type=Path, required=True, help="dataset folder")
    parser.add_argument(
        "--weights", type=Path, default=DEFAULT_WEIGHTS, help="default: the shipped weights"
    )
    parser.add_argument("--split", default="test", help="train, val, test or calib")
    parser.add_argument(
        "--threshold", type=float, default=None, help="confidence, 0-1 (default: the weights' own)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument(
        "--no-edge-head",
        dest="edge_head",
        action="store_false",
        help="score the regressed boxes unsnapped",
    )
    parser.add_argument(
        "--no-crop-stage",
        dest="crop_stage",
        action="store_false",
        help="score the first stage's peaks alone",
    )
    parser.add_argument(
        "--precision",
        choices=get_args(RequestedPrecision),
        default="auto",
        help="the convolutions' arithmetic (default auto: bf16 where the CPU has it natively)",
    )
    parser.add_argument(
        "--runtime",
        choices=get_args(RequestedRuntime),
        default="auto",
        help="what runs the compiled graphs (default auto: onnxruntime in float32 where it "
        "is installed, else torch)",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")


def run(args: argparse.Namespace) -> int:
    problem = None
    if args.threshold is not None and not 0.0 <= args.threshold <= 1.0:
        problem = f"threshold: {args.threshold} is not in 0-1"
    elif args.threads < 1:
        problem = f"threads: {args.threads} is not a positive count"
    if problem is None:
        try:
            report = evaluate(
                args.weights,
                args.data,
                args.split,
                threshold=args.threshold,
                threads=args.threads,
                edge_head=args.edge_head,
                crop_stage=args.crop_stage,
                precision=args.precision,
                runtime=args.runtime,
            )
        # unreadable weights, a split that is not there, onnxruntime where it cannot run
        except (DetectorError, RuntimeUnavailable) as exc:
            problem = str(exc)
    if problem is not None:
        print(f"chaser detector evaluate: {problem}", file=sys.stderr)
        return 2
    text = json.dumps(report, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m detector_service.evaluation", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
