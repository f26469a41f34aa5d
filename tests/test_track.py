"""``BoxTrack``: hysteresis in time over a detector's boxes (``TrackHysteresis``)."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from detector_service.track import BoxTrack
from shared_schemas.config import DetectorLink, TrackHysteresis
from shared_schemas.detector import DetectedBox, DetectorInfo
from sim_server.observation import DetectorObserver

THRESHOLD = 0.3
FRACTION = 0.5
LOW = FRACTION * THRESHOLD


def box(x: float, y: float, side: float, confidence: float) -> DetectedBox:
    """A square box of ``side`` px centred on (x, y)."""
    half = side / 2.0
    return DetectedBox(
        x_low=x - half, y_low=y - half, x_high=x + half, y_high=y + half, confidence=confidence
    )


def corners(b: DetectedBox) -> tuple[float, float, float, float]:
    return (b.x_low, b.y_low, b.x_high, b.y_high)


def track(**hysteresis: float) -> BoxTrack:
    return BoxTrack(TrackHysteresis(threshold_fraction=FRACTION, **hysteresis), THRESHOLD)


def test_off_takes_the_best_box_above_the_threshold_only() -> None:
    off = BoxTrack(TrackHysteresis(enabled=False), THRESHOLD)
    assert off.request_threshold == THRESHOLD
    seen = box(50, 50, 8, 0.9)
    assert off.choose([seen]) == seen
    assert off.choose([box(50, 50, 8, 0.2)]) is None
    assert off.choose([seen]) == seen
    assert off.choose([box(50, 50, 8, 0.2)]) is None  # even right after a confident box


def test_a_weak_box_where_the_drone_was_continues_the_track() -> None:
    t = track()
    assert t.request_threshold == LOW
    assert t.choose([box(50, 50, 8, 0.9)]) is not None
    weak = box(58, 52, 8, 0.16)  # 8.2 px from the last centre, within 2 x 8 px
    assert t.choose([weak]) == weak
    # The gate follows the track: measured from the weak box's centre now.
    weaker = box(70, 52, 8, 0.155)
    assert t.choose([weaker]) == weaker


def test_weak_boxes_away_from_the_track_or_under_its_threshold_are_not_taken() -> None:
    t = track()
    t.choose([box(50, 50, 8, 0.9)])
    assert t.choose([box(67, 50, 8, 0.2)]) is None  # 17 px away: beyond 2 x 8 px
    t.choose([box(50, 50, 8, 0.9)])
    assert t.choose([box(50, 50, 8, 0.149)]) is None  # right there, but under 0.15


def test_a_confident_box_elsewhere_wins_over_a_weak_one_on_the_track() -> None:
    t = track()
    t.choose([box(50, 50, 8, 0.9)])
    elsewhere, near = box(120, 30, 6, 0.5), box(51, 50, 8, 0.25)
    assert t.choose([elsewhere, near]) == elsewhere
    # The weak box is on the old track, not the new one.
    assert t.choose([box(51, 50, 8, 0.25)]) is None


def test_the_weakest_boxes_take_the_most_confident_in_the_gate() -> None:
    t = track()
    t.choose([box(50, 50, 8, 0.9)])
    far, nearer, near = box(90, 90, 8, 0.28), box(54, 50, 8, 0.2), box(50, 51, 8, 0.16)
    assert t.choose([far, nearer, near]) == nearer


def test_a_frame_without_a_box_ends_the_track() -> None:
    t = track()
    t.choose([box(50, 50, 8, 0.9)])
    assert t.choose([]) is None
    assert t.choose([box(50, 50, 8, 0.2)]) is None


def test_the_track_needs_a_confident_box_after_max_steps_weak_ones() -> None:
    t = track(max_steps=3)
    t.choose([box(50, 50, 8, 0.9)])
    assert all(t.choose([box(50, 50, 8, 0.2)]) is not None for _ in range(3))
    assert t.choose([box(50, 50, 8, 0.2)]) is None
    assert t.choose([box(50, 50, 8, 0.2)]) is None
    # A confident box starts the count again.
    t.choose([box(50, 50, 8, 0.9)])
    assert t.choose([box(50, 50, 8, 0.2)]) is not None


def test_a_tiny_box_gets_the_least_gate() -> None:
    t = track(min_gate_px=4.0)
    t.choose([box(50, 50, 1, 0.9)])  # 2 x 1 px would be a 2 px gate
    assert t.choose([box(53.5, 50, 1, 0.2)]) is not None
    t.choose([box(50, 50, 1, 0.9)])
    assert t.choose([box(54.5, 50, 1, 0.2)]) is None


def test_reset_forgets_the_track() -> None:
    t = track()
    t.choose([box(50, 50, 8, 0.9)])
    t.reset()
    assert t.choose([box(50, 50, 8, 0.2)]) is None


def test_the_weak_threshold_is_a_fraction_of_the_detectors() -> None:
    assert TrackHysteresis().threshold_fraction == 0.5  # on by default
    strict = BoxTrack(TrackHysteresis(threshold_fraction=0.9), 0.5)
    assert strict.request_threshold == 0.45
    strict.choose([box(50, 50, 8, 0.9)])
    assert strict.choose([box(50, 50, 8, 0.44)]) is None
    strict.choose([box(50, 50, 8, 0.9)])
    assert strict.choose([box(50, 50, 8, 0.46)]) is not None


def test_the_link_refuses_bad_hysteresis_naming_the_field() -> None:
    for bad in ({"threshold_fraction": 1.0}, {"threshold_fraction": 0}, {"gate": 0}):
        with pytest.raises(ValidationError, match=next(iter(bad))):
            DetectorLink.model_validate({"track": bad})
    off = DetectorLink.model_validate({"track": {"enabled": False}})
    assert not off.track.enabled
    with pytest.raises(ValidationError, match="threshold_fraction"):
        DetectorLink.model_validate({"track": {"threshold_fraction": None}})


class ScriptedDetector:
    """A detector client answering each frame with the next of a list of answers."""

    url = "http://127.0.0.1:9"

    def __init__(self, answers: list[list[DetectedBox]]) -> None:
        self.answers = answers
        self.thresholds: list[float | None] = []

    def info(self) -> DetectorInfo:
        raise AssertionError("the link's own threshold needs no GET /v1/info")

    def detect(self, image_rgb: np.ndarray, threshold: float | None) -> list[DetectedBox]:
        self.thresholds.append(threshold)
        return self.answers.pop(0)


def test_the_sims_observer_asks_for_weak_boxes_and_forgets_them_between_episodes() -> None:
    link = DetectorLink.model_validate(
        {"threshold": THRESHOLD, "track": {"threshold_fraction": FRACTION}}
    )
    seen, weak = box(50, 50, 8, 0.9), box(52, 50, 8, 0.2)
    client = ScriptedDetector([[seen], [weak], [seen], [weak]])
    observer = DetectorObserver(link, client)
    frame, rng = np.zeros((120, 160, 3), np.uint8), np.random.default_rng(0)
    assert observer.observe(None, 10.0, frame, rng).box_px == corners(seen)
    continued = observer.observe(None, 10.0, frame, rng)
    assert continued.box_px == corners(weak) and continued.confidence == 0.2
    assert observer.observe(None, 10.0, frame, rng).box_px == corners(seen)
    observer.reset()  # what the env does on reset: a new episode starts without a track
    assert observer.observe(None, 10.0, frame, rng).box_px is None
    assert client.thresholds == [LOW] * 4
