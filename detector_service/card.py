"""The shipped detector's model card: how it was made, how well it does, how fast.

``python -m detector_service.card --weights W --data D --command "..."`` picks the
default confidence threshold (the lowest that puts a box on at most 5 % of the frames
without an intruder) on the dataset's calibration split, thousands of empty frames
(``chaser detector dataset --calib N``), or on the validation split's empty frames
for a dataset without one, and writes it into ``W``, evaluates the
weights on the dataset's held-out test split (and again without the edge head, if
the weights have one), times one forward pass per resolution on one thread on a test
frame holding a drone, and writes ``W`` with a ``.json`` suffix. All of that runs in
float32, the arithmetic every CPU computes alike; where this CPU has native bfloat16,
the card also scores the test split and times the passes in it (``test_bf16``,
``latency_ms_one_thread_bf16``), as ``auto`` serves there. The card also holds the
``oracle_noise`` measured from those errors (edge jitter, miss rate by distance), the
numbers that let a policy trained on the fast oracle meet a detector's errors:
``detector_noise()`` reads them back for ``chaser train --oracle-noise detector``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import torch

from detector_service.cpu import native_bf16
from detector_service.data import YoloDataset, read_meta
from detector_service.dataset import CONFIG_FILE, DIGESTS_FILE, DatasetConfig
from detector_service.evaluation import DISTANCE_BUCKETS, IOU_HIT, evaluate, iou
from detector_service.model import (
    CenterNet,
    Detector,
    count_parameters,
    load_weights,
    save_weights,
    weights_extra,
)
from detector_service.onnx_graphs import onnxruntime_installed
from detector_service.settings import DEFAULT_WEIGHTS
from shared_schemas.config import OracleNoise
from shared_schemas.detector import Precision, RequestedRuntime, Runtime

REFERENCE_PRECISION: Precision = "fp32"
REFERENCE_RUNTIME: Runtime = "torch"
"""The arithmetic and runtime a card's own figures are in, on every install: float32
in PyTorch's graphs; ``test_bf16`` and ``test_onnxruntime`` stand beside them."""

SHIPPED_CARD = DEFAULT_WEIGHTS.with_suffix(".json")
LATENCY_SIZES: tuple[tuple[int, int], ...] = ((160, 120), (320, 240), (640, 480))
THRESHOLDS = tuple(round(0.005 * i, 3) for i in range(10, 101))
"""0.05, 0.055, ..., 0.5. Around the chosen threshold the detection rate moves about 0.7
points per 0.01 (the 30-epoch weights on their test split: 80.4 % at 0.3, 78.6 % at 0.325),
so a coarse grid gives away drones to stay under the false-alarm limit; and on 4 000
calibration frames the false-alarm rate is known to about 0.35 points (the binomial
standard error at 5 %), which moves the threshold by about 0.006: a finer step would
resolve noise."""
MAX_FALSE_ALARM = 0.05
"""The share of the empty (no-intruder) frames the chosen threshold may put a box on."""


class CardError(Exception):
    """A model card that is missing or lacks the measured noise, or no empty frames to
    set its threshold on."""


class SweepRow(TypedDict):
    """One threshold of ``threshold_sweep``: a rate is None on a split without such
    frames (the calibration split's detection rate; a split without empty frames'
    false alarms)."""

    threshold: float
    detection_rate: float | None
    false_alarm_rate: float | None


def oracle_noise(evaluation: dict[str, Any]) -> OracleNoise:
    """Edge jitter and a miss rate at each distance bucket's middle, from ``evaluate``."""
    points: list[tuple[float, float]] = []
    for name, lo, hi in DISTANCE_BUCKETS:
        rate = evaluation["by_distance"][name]["detection_rate"]
        if rate is None:
            continue
        middle = (lo + hi) / 2.0 if math.isfinite(hi) else lo + 5.0
        points.append((middle, round(1.0 - rate, 4)))
    jitter = evaluation.get("edge_jitter") or 0.0
    return OracleNoise(edge_jitter=round(min(jitter, 1.0), 4), miss_rate=points)


def threshold_sweep(
    weights: Path, data: Path, split: str = "val", thresholds: Sequence[float] = THRESHOLDS
) -> list[SweepRow]:
    """Detection rate and false-alarm rate on ``split`` at each threshold, one pass.

    The most confident box does not depend on the threshold, only whether it passes;
    so one decode at the lowest threshold tells every row.
    """
    detector = Detector(
        load_weights(weights), precision=REFERENCE_PRECISION, runtime=REFERENCE_RUNTIME
    )
    split_data = YoloDataset(data, split)
    lowest = min(thresholds)
    hits: list[tuple[float, bool]] = []  # (top confidence, top box hits), visible frames
    negatives: list[float] = []  # top confidence (0: none), empty frames
    for i in range(len(split_data)):
        truths = split_data.boxes(i)
        dets = detector.detect(split_data.image(i), lowest)
        top = dets[0].confidence if dets else 0.0
        if truths:
            hit = bool(dets) and max(iou(dets[0].box(), t) for t in truths) >= IOU_HIT
            hits.append((top, hit))
        else:
            negatives.append(top)
    rows: list[SweepRow] = []
    for t in sorted(thresholds):
        rate = float(np.mean([hit and conf >= t for conf, hit in hits])) if hits else None
        alarms = float(np.mean([conf >= t for conf in negatives])) if negatives else None
        rows.append(SweepRow(threshold=t, detection_rate=rate, false_alarm_rate=alarms))
    return rows


def threshold_split(data: Path) -> str:
    """The split whose empty frames set the threshold: the calibration split when the
    dataset has one with frames, else the validation split."""
    has_calib = (data / "meta" / "calib.jsonl").is_file() and bool(read_meta(data, "calib"))
    return "calib" if has_calib else "val"


def choose_threshold(rows: Sequence[SweepRow], max_false_alarm: float = MAX_FALSE_ALARM) -> float:
    """The lowest threshold (the most detections) whose false-alarm rate is acceptable
    (``rows`` from ``threshold_sweep``, on a split with empty frames), else the highest."""
    if not rows:
        raise CardError("no thresholds to choose from")
    for row in rows:
        alarms = row["false_alarm_rate"]
        if alarms is None:
            raise CardError("no empty frames to set the threshold on")
        if alarms <= max_false_alarm:
            return row["threshold"]
    return rows[-1]["threshold"]


def set_threshold(weights: Path, threshold: float) -> None:
    """Rewrite ``weights`` with ``threshold`` as the model's default."""
    model = load_weights(weights)
    model.config = model.config.model_copy(update={"threshold": threshold})
    save_weights(weights, model, extra=weights_extra(weights))


def drone_frames(data: Path, split: str = "test") -> dict[tuple[int, int], np.ndarray]:
    """The split's first frame holding a drone at each size in LATENCY_SIZES (if any).

    A frame with a box is the one to time: the edge head only runs on a box.
    """
    split_data = YoloDataset(data, split)
    frames: dict[tuple[int, int], np.ndarray] = {}
    for i in range(len(split_data)):
        size = split_data.native_resolution(i)
        if size in LATENCY_SIZES and size not in frames and split_data.boxes(i):
            frames[size] = split_data.image(i)
        if len(frames) == len(LATENCY_SIZES):
            break
    return frames


def latency_ms(
    detector: Detector,
    repeats: int = 50,
    frames: dict[tuple[int, int], np.ndarray] | None = None,
) -> dict[str, float]:
    """Median ms per forward pass (batch 1, one thread) at each size in LATENCY_SIZES,
    on ``frames`` where given (else uniform noise, which holds no box)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    out: dict[str, float] = {}
    try:
        for w, h in LATENCY_SIZES:
            given = (frames or {}).get((w, h))
            frame = given if given is not None else rng.integers(0, 256, (h, w, 3), np.uint8)
            for _ in range(5):
                detector.detect(frame)
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                detector.detect(frame)
                times.append(time.perf_counter() - start)
            out[f"{w}x{h}"] = round(1000.0 * float(np.median(times)), 3)
    finally:
        torch.set_num_threads(previous)
    return out


def make_card(
    weights: Path, data: Path, command: str, run_summary: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The card of ``weights``; ``run_summary`` fills in for weights saved without one."""
    torch.set_num_threads(1)
    sweep = threshold_sweep(weights, data, "val")
    rule_split = threshold_split(data)
    rule_sweep = sweep if rule_split == "val" else threshold_sweep(weights, data, rule_split)
    chosen = choose_threshold(rule_sweep)
    set_threshold(weights, chosen)
    alarms = next(row["false_alarm_rate"] for row in rule_sweep if row["threshold"] == chosen)
    model = load_weights(weights)
    extra = weights_extra(weights)
    evaluation = evaluate(
        weights, data, "test", precision=REFERENCE_PRECISION, runtime=REFERENCE_RUNTIME
    )
    frames = drone_frames(data)
    return {
        "weights": weights.name,
        "bytes": weights.stat().st_size,
        "parameters": count_parameters(model),
        "architecture": model.config.model_dump(mode="json"),
        "command": command,
        "train": extra.get("train"),
        "run": extra.get("run") or run_summary,
        "init": extra.get("init"),
        "crops": extra.get("crops"),
        "data": str(data),
        "dataset": _dataset_config(data),
        "dataset_digests": _dataset_digests(data),
        "threshold": model.config.threshold,
        "threshold_rule": {
            "split": rule_split,
            "empty_frames": _empty_frames(data, rule_split),
            "max_false_alarm": MAX_FALSE_ALARM,
            "false_alarm_rate": alarms,
            "met": alarms is not None and alarms <= MAX_FALSE_ALARM,
        },
        "threshold_sweep_val": sweep,
        **({"threshold_sweep_calib": rule_sweep} if rule_split == "calib" else {}),
        "inference_precision": REFERENCE_PRECISION,
        "inference_runtime": REFERENCE_RUNTIME,
        "test": evaluation,
        **_without_second_stage(weights, data, model, frames),
        "latency_ms_one_thread": latency_ms(
            Detector(model, precision=REFERENCE_PRECISION, runtime=REFERENCE_RUNTIME), frames=frames
        ),
        **_in_bf16(weights, data, model, frames),
        **_on_onnxruntime(weights, data, model, frames),
        "oracle_noise": oracle_noise(evaluation).model_dump(mode="json"),
    }


def _empty_frames(data: Path, split: str) -> int:
    """How many frames of ``split`` hold no drone: what the threshold's rule rests on."""
    return sum(not record["positive"] for record in read_meta(data, split))


def _dataset_config(data: Path) -> dict[str, Any] | None:
    """The ``DatasetConfig`` ``data`` was generated with (None for data made before
    datasets recorded it)."""
    path = data / CONFIG_FILE
    return (
        DatasetConfig.model_validate_json(path.read_text()).model_dump(mode="json")
        if path.is_file()
        else None
    )


def _dataset_digests(data: Path) -> dict[str, Any] | None:
    """Each split's digests as ``data`` records them (None for data made before datasets
    recorded them), so whoever renders the data again can tell it is the same."""
    path = data / DIGESTS_FILE
    digests: dict[str, Any] | None = json.loads(path.read_text()) if path.is_file() else None
    return digests


def _without_second_stage(
    weights: Path, data: Path, model: CenterNet, frames: dict[tuple[int, int], np.ndarray]
) -> dict[str, Any]:
    """The test split and the latency with the edge head or the crop stage switched off,
    when the weights have one: what ``chaser detector serve --no-edge-head`` or
    ``--no-crop-stage`` trades for its lower latency (at the weights' threshold)."""
    if model.refine is not None:
        name = "edge_head"
    elif model.crops is not None:
        name = "crop_stage"
    else:
        return {}
    edge_head, crop_stage = name != "edge_head", name != "crop_stage"  # the one switched off
    evaluation = evaluate(
        weights,
        data,
        "test",
        edge_head=edge_head,
        crop_stage=crop_stage,
        precision=REFERENCE_PRECISION,
        runtime=REFERENCE_RUNTIME,
    )
    detector = Detector(
        model,
        refine=edge_head,
        crop_stage=crop_stage,
        precision=REFERENCE_PRECISION,
        runtime=REFERENCE_RUNTIME,
    )
    return {
        f"test_without_{name}": _headline(evaluation),
        f"latency_ms_one_thread_without_{name}": latency_ms(detector, frames=frames),
    }


def _in_bf16(
    weights: Path, data: Path, model: CenterNet, frames: dict[tuple[int, int], np.ndarray]
) -> dict[str, Any]:
    """The test split and the latency with the convolutions in bfloat16, at the same
    threshold: what ``auto`` serves on this CPU. Only where bfloat16 is native: emulated,
    it would take several times float32's time and say nothing of what is served."""
    if not native_bf16():
        return {"test_bf16": None, "latency_ms_one_thread_bf16": None}
    test, latency = _scored_beside(weights, data, model, frames, "bf16", "auto")
    return {"test_bf16": test, "latency_ms_one_thread_bf16": latency}


def _on_onnxruntime(
    weights: Path, data: Path, model: CenterNet, frames: dict[tuple[int, int], np.ndarray]
) -> dict[str, Any]:
    """The test split and the latency in float32 on ONNX Runtime, at the same threshold:
    what ``auto`` serves on a CPU without native bfloat16 (``onnx_graphs``). The card's
    own figures are PyTorch's graphs, the reference arithmetic on every install."""
    if not onnxruntime_installed():
        return {"test_onnxruntime": None, "latency_ms_one_thread_onnxruntime": None}
    test, latency = _scored_beside(weights, data, model, frames, "fp32", "onnxruntime")
    return {"test_onnxruntime": test, "latency_ms_one_thread_onnxruntime": latency}


def _scored_beside(
    weights: Path,
    data: Path,
    model: CenterNet,
    frames: dict[tuple[int, int], np.ndarray],
    precision: Precision,
    runtime: RequestedRuntime,
) -> tuple[dict[str, Any], dict[str, float]]:
    """The test split's headline and the latency in another arithmetic or runtime than
    the card's reference, at the same threshold."""
    evaluation = evaluate(weights, data, "test", precision=precision, runtime=runtime)
    detector = Detector(model, precision=precision, runtime=runtime)
    return _headline(evaluation), latency_ms(detector, frames=frames)


def _headline(evaluation: dict[str, Any]) -> dict[str, Any]:
    """What a card keeps of an evaluation beside its main one."""
    keep = ("detection_rate", "mean_iou", "precision", "recall", "edge_jitter", "misses")
    return {k: evaluation[k] for k in keep} | {"by_resolution": evaluation["by_resolution"]}


def detector_noise(path: Path = SHIPPED_CARD) -> OracleNoise:
    """The oracle noise measured for the shipped detector."""
    try:
        card = json.loads(path.read_text())
        return OracleNoise.model_validate(card["oracle_noise"])
    except (OSError, ValueError, KeyError) as exc:
        raise CardError(f"{path}: no measured oracle_noise ({exc})") from exc


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m detector_service.card", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--data", type=Path, required=True, help="dataset with a test split")
    parser.add_argument("--command", default="", help="the command that made the weights")
    parser.add_argument("--run-summary", type=Path, help="JSON summary printed by the training")
    args = parser.parse_args(argv)
    summary = json.loads(args.run_summary.read_text()) if args.run_summary else None
    card = make_card(args.weights, args.data, args.command, summary)
    path = args.weights.with_suffix(".json")
    path.write_text(json.dumps(card, indent=2) + "\n")
    print(json.dumps({k: card[k] for k in ("parameters", "latency_ms_one_thread")}, indent=2))
    print(json.dumps({k: v for k, v in card["test"].items() if k != "by_condition"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
