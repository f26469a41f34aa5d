"""Where the observed box comes from: the oracle (exact or noisy) or the detector.

The env always knows the true box (the intruder's hull projected into the camera,
empty when out of view or occluded); that box scores the reward and decides the
lost limit, so the task stays "keep the real intruder centred" whatever the
perception. What the policy *sees* is the observed box made here:

* ``OracleObserver``: the true box, optionally with detector-like errors
  (``OracleNoise``: edge jitter proportional to the box size, and a miss rate by
  distance), drawn from the env's own noise generator so a seeded env repeats;
* ``DetectorObserver``: the rendered frame sent to the detector service; the most
  confident box wins (or, with ``DetectorLink.track`` set, a weaker box where the
  drone was the frame before: ``detector_service.track``). A detector that cannot
  be reached raises ``DetectorUnavailable`` (503, naming its URL) instead of
  passing an empty box off as "not seen".
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from detector_service.track import BoxDetector, TrackedDetector
from shared_schemas.config import DetectorLink, OracleNoise
from sim_server.camera import PixelBox
from sim_server.errors import DetectorRefused, DetectorUnavailable


@dataclass(frozen=True, slots=True)
class Observed:
    """The box the policy sees (None: not seen), with how it was obtained."""

    box_px: PixelBox | None
    confidence: float | None = None
    latency_ms: float | None = None


class Observer(Protocol):
    def observe(
        self,
        true_box: PixelBox | None,
        distance_m: float,
        frame: np.ndarray | None,
        rng: np.random.Generator,
    ) -> Observed: ...

    @property
    def needs_frame(self) -> bool: ...

    def reset(self) -> None:
        """Forget what earlier episodes saw."""


def miss_probability(points: list[tuple[float, float]], distance_m: float) -> float:
    """Linear between the (distance, probability) points, flat beyond the ends."""
    if not points:
        return 0.0
    distances = [d for d, _ in points]
    rates = [q for _, q in points]
    return float(np.interp(distance_m, distances, rates))


class OracleObserver:
    """The true box, with ``noise`` applied when it is not all zero."""

    needs_frame = False

    def __init__(self, noise: OracleNoise, width: int, height: int) -> None:
        self.noise = noise
        self.width = width
        self.height = height
        self.exact = noise.edge_jitter == 0.0 and not any(q > 0 for _, q in noise.miss_rate)

    def reset(self) -> None:
        """Nothing to forget: every box is drawn afresh."""

    def observe(
        self,
        true_box: PixelBox | None,
        distance_m: float,
        frame: np.ndarray | None,
        rng: np.random.Generator,
    ) -> Observed:
        if true_box is None or self.exact:
            return Observed(true_box)
        if rng.random() < miss_probability(self.noise.miss_rate, distance_m):
            return Observed(None)
        x0, y0, x1, y1 = true_box
        sx = self.noise.edge_jitter * (x1 - x0)
        sy = self.noise.edge_jitter * (y1 - y0)
        e = rng.normal(0.0, 1.0, 4)
        nx0, nx1 = sorted((x0 + e[0] * sx, x1 + e[2] * sx))
        ny0, ny1 = sorted((y0 + e[1] * sy, y1 + e[3] * sy))
        nx0, nx1 = max(0.0, nx0), min(float(self.width), nx1)
        ny0, ny1 = max(0.0, ny0), min(float(self.height), ny1)
        if nx1 <= nx0 or ny1 <= ny0:
            return Observed(None)
        return Observed((nx0, ny0, nx1, ny1))


class DetectorObserver:
    """The detector service's box of the drone in the rendered frame: its most
    confident box, or a weaker one continuing the last (``link.track``)."""

    needs_frame = True

    def __init__(self, link: DetectorLink, client: BoxDetector | None = None) -> None:
        self.link = link
        if client is None:
            from detector_service.client import DetectorClient

            client = DetectorClient(link.url, timeout_s=link.timeout_s)
        self.detector = TrackedDetector(client, link.track, link.threshold)

    def reset(self) -> None:
        self.detector.reset()

    def observe(
        self,
        true_box: PixelBox | None,
        distance_m: float,
        frame: np.ndarray | None,
        rng: np.random.Generator,
    ) -> Observed:
        if frame is None:
            raise ValueError("the detector observer needs the rendered frame")
        from detector_service.client import DetectorRequestError
        from detector_service.client import DetectorUnavailable as ClientUnavailable

        start = time.perf_counter()
        try:
            best = self.detector.box(frame)
        except ClientUnavailable as exc:
            raise DetectorUnavailable(self.link.url, exc.reason) from exc
        except DetectorRequestError as exc:
            raise DetectorRefused(self.link.url, str(exc)) from exc
        latency = 1000.0 * (time.perf_counter() - start)
        if best is None:
            return Observed(None, None, latency)
        box = (best.x_low, best.y_low, best.x_high, best.y_high)
        return Observed(box, best.confidence, latency)


def make_observer(
    mode: str, noise: OracleNoise, link: DetectorLink, width: int, height: int
) -> OracleObserver | DetectorObserver:
    if mode == "detector":
        return DetectorObserver(link)
    return OracleObserver(noise, width, height)
