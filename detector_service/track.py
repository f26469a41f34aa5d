"""Which of a frame's boxes is the drone, given the box taken the frame before.

A detector scores each frame on its own, so a drone whose confidence dips under the
threshold for a frame is "not seen" although it sits where it was. ``BoxTrack``
keeps the box it took last and, in a frame with no box above the detector's
threshold, takes the most confident box at or above ``threshold_fraction`` of that
threshold whose centre lies within the gate of the last box's centre (see
``shared_schemas.config.TrackHysteresis`` for why). A box above the detector's
threshold always wins, so the track only fills the detector's gaps and never hides a
confident box elsewhere. After ``max_steps`` weak boxes in a row the track needs a
confident box again, so it cannot follow a false alarm for long.

Ask the detector for boxes down to ``request_threshold`` and give them, most confident
first, to ``choose``; ``TrackedDetector`` does both over a detector client, for the
sim's ``detector`` mode and the MAVLink bridge's detector source.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from shared_schemas.config import TrackHysteresis
from shared_schemas.detector import DetectedBox, DetectorInfo


class BoxTrack:
    """One drone's track across the frames of one camera; ``reset`` between episodes."""

    def __init__(self, hysteresis: TrackHysteresis, threshold: float) -> None:
        self.hysteresis = hysteresis
        self.threshold = threshold
        self._last: DetectedBox | None = None
        self._weak_steps = 0

    @property
    def request_threshold(self) -> float:
        """The confidence down to which the detector should return boxes."""
        if not self.hysteresis.enabled:
            return self.threshold
        return self.hysteresis.threshold_fraction * self.threshold

    def reset(self) -> None:
        self._last = None
        self._weak_steps = 0

    def choose(self, boxes: Sequence[DetectedBox]) -> DetectedBox | None:
        """This frame's box of the drone (None: not seen); ``boxes`` most confident first."""
        chosen: DetectedBox | None = None
        if boxes and boxes[0].confidence >= self.threshold:
            chosen, self._weak_steps = boxes[0], 0
        elif self._may_continue():
            chosen = next((b for b in boxes if self._continues(b)), None)
            self._weak_steps = self._weak_steps + 1 if chosen is not None else 0
        else:
            self._weak_steps = 0
        self._last = chosen
        return chosen

    def _may_continue(self) -> bool:
        return (
            self.hysteresis.enabled
            and self._last is not None
            and self._weak_steps < self.hysteresis.max_steps
        )

    def _continues(self, box: DetectedBox) -> bool:
        """At or above the weak threshold, its centre within the gate of the last box's."""
        last = self._last
        assert last is not None
        if box.confidence < self.request_threshold:
            return False
        side = max(last.x_high - last.x_low, last.y_high - last.y_low)
        radius = max(self.hysteresis.gate * side, self.hysteresis.min_gate_px)
        dx = (box.x_low + box.x_high - last.x_low - last.x_high) / 2.0
        dy = (box.y_low + box.y_high - last.y_low - last.y_high) / 2.0
        return math.hypot(dx, dy) <= radius


class BoxDetector(Protocol):
    """What a track needs of a detector client (``detector_service.client``): the
    model's default threshold, and a frame's boxes down to a confidence, best first."""

    url: str

    def info(self) -> DetectorInfo: ...

    def detect(self, image_rgb: np.ndarray, threshold: float | None) -> list[DetectedBox]: ...


class TrackedDetector:
    """A detector client's boxes of one camera through a ``BoxTrack``.

    ``threshold`` None takes the model's own default, asked of the service
    (``GET /v1/info``) with the first frame, so a service that is down fails on a frame,
    as every other call does, not when the caller is built.
    """

    def __init__(
        self, client: BoxDetector, hysteresis: TrackHysteresis, threshold: float | None = None
    ) -> None:
        self.client = client
        self.hysteresis = hysteresis
        self.threshold = threshold
        self._track: BoxTrack | None = None

    def box(self, image_rgb: np.ndarray) -> DetectedBox | None:
        """The drone's box in this frame (None: not seen); raises what the client raises."""
        if self._track is None:
            threshold = self.threshold
            if threshold is None:
                threshold = self.client.info().model.default_threshold
            self._track = BoxTrack(self.hysteresis, threshold)
        return self._track.choose(self.client.detect(image_rgb, self._track.request_threshold))

    def reset(self) -> None:
        """A new episode, or a camera that looked away: no track to continue."""
        if self._track is not None:
            self._track.reset()
