"""The detector behind the HTTP shell: frames in, wire answers out, no Flask.

Boxes leave clipped to the image (a box centre near an edge can decode to a box
that hangs over it) and degenerate boxes are dropped, so every ``DetectedBox``
on the wire lies inside the frame it describes, like the sim's oracle boxes.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np

from detector_service.cpu import RequestedPrecision
from detector_service.model import Detection, Detector, load_weights
from shared_schemas.detector import DetectedBox, DetectResponse, ModelInfo, RequestedRuntime


def clip(detections: list[Detection], width: int, height: int) -> list[DetectedBox]:
    """Detections as wire boxes inside the ``width`` x ``height`` image, best first."""
    boxes = []
    for d in detections:
        x0, x1 = min(max(d.x_low, 0.0), width), min(max(d.x_high, 0.0), width)
        y0, y1 = min(max(d.y_low, 0.0), height), min(max(d.y_high, 0.0), height)
        if x1 > x0 and y1 > y0:
            confidence = min(max(d.confidence, 0.0), 1.0)
            boxes.append(
                DetectedBox.model_construct(
                    x_low=x0, y_low=y0, x_high=x1, y_high=y1, confidence=confidence, label="drone"
                )
            )
    return boxes


class DetectorService:
    """One loaded model; safe to share between a worker's threads (inference only reads it)."""

    def __init__(self, detector: Detector, weights_name: str, weights_sha256: str) -> None:
        self.detector = detector
        self.model_info = ModelInfo(
            name=type(detector.model).__name__,
            parameters=detector.parameters,
            weights=weights_name,
            weights_sha256=weights_sha256,
            train_size=detector.config.train_size,
            stride=detector.config.stride,
            default_threshold=detector.default_threshold,
            top_k=detector.max_boxes,
            edge_head=detector.refine,
            crop_stage=detector.crop_stage,
            precision=detector.precision,
            runtime=detector.runtime,
        )

    @classmethod
    def from_file(
        cls,
        path: Path,
        edge_head: bool = True,
        crop_stage: bool = True,
        precision: RequestedPrecision = "auto",
        runtime: RequestedRuntime = "auto",
    ) -> DetectorService:
        """Load ``path`` (``WeightsError`` if it is missing or not a weights file;
        ``RuntimeUnavailable`` for a runtime asked for by name that cannot run here)."""
        detector = Detector(
            load_weights(path),
            refine=edge_head,
            crop_stage=crop_stage,
            precision=precision,
            runtime=runtime,
        )
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        return cls(detector, path.name, digest)

    def detect(
        self, frames: np.ndarray, threshold: float | None, started: float
    ) -> tuple[list[DetectResponse], float]:
        """Answers for an (N, H, W, 3) uint8 stack, and the model's own time in seconds.

        ``started`` is the ``perf_counter`` time the request's body was read, so each
        answer's ``latency_ms`` covers decoding as well as inference.
        """
        height, width = int(frames.shape[1]), int(frames.shape[2])
        t0 = time.perf_counter()
        per_frame = self.detector.detect_batch(list(frames), threshold)
        inference_s = time.perf_counter() - t0
        boxes = [clip(d, width, height) for d in per_frame]
        latency_ms = (time.perf_counter() - started) * 1e3
        answers = [
            DetectResponse.model_construct(
                width=width, height=height, boxes=b, latency_ms=latency_ms
            )
            for b in boxes
        ]
        return answers, inference_s
