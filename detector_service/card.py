"""The shipped detector's model card: how it was made, how well it does, how fast.

``python -m detector_service.card --weights W --data D --command "..."`` evaluates the
weights on the dataset's held-out test split, times one forward pass per resolution
on one thread, and writes ``W`` with a ``.json`` suffix. The card also holds the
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
from typing import Any

import numpy as np
import torch

from detector_service.model import Detector, count_parameters, load_weights
from detector_service.train import DISTANCE_BUCKETS, evaluate
from shared_schemas.config import OracleNoise

SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "detector.pt"
SHIPPED_CARD = SHIPPED_WEIGHTS.with_suffix(".json")
LATENCY_SIZES: tuple[tuple[int, int], ...] = ((160, 120), (320, 240), (640, 480))


class CardError(Exception):
    """A model card that is missing or lacks the measured noise."""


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


def latency_ms(detector: Detector, repeats: int = 50) -> dict[str, float]:
    """Median ms per forward pass (batch 1, one thread) at each size in LATENCY_SIZES."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    out: dict[str, float] = {}
    try:
        for w, h in LATENCY_SIZES:
            frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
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
    model = load_weights(weights)
    payload = torch.load(weights, map_location="cpu", weights_only=True)
    evaluation = evaluate(weights, data, "test", threads=1)
    return {
        "weights": weights.name,
        "bytes": weights.stat().st_size,
        "parameters": count_parameters(model),
        "architecture": model.config.model_dump(mode="json"),
        "command": command,
        "train": payload.get("extra", {}).get("train"),
        "run": payload.get("extra", {}).get("run") or run_summary,
        "data": str(data),
        "test": evaluation,
        "latency_ms_one_thread": latency_ms(Detector(model)),
        "oracle_noise": oracle_noise(evaluation).model_dump(mode="json"),
    }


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
    parser.add_argument("--weights", type=Path, default=SHIPPED_WEIGHTS)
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
