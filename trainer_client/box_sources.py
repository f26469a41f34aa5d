"""Where the MAVLink bridge gets the intruder's box from: the seam between it and vision.

A ``BoxSource`` answers "where is the intruder in the chaser's image now?" as a
normalised box (``shared_schemas.sim``'s convention) or ``None`` when it is not
seen, stamped with the time it was seen so a stalled source shows as stale:

* ``SimOracleBoxes``: the sim's oracle box of the env a MAVLink vehicle flies, from
  ``GET /v1/envs/{id}/mavlink`` (the latest chase step's observation);
* ``DetectorBoxes``: frames from a ``FrameSource`` (the sim's camera over REST, or a
  real camera through OpenCV) sent to the detector service, the best box kept.

The velocities and heading of the observation do not come from here: the bridge
reads them from the vehicle's own telemetry, as it must on a real vehicle.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from detector_service.track import TrackedDetector
from shared_schemas.config import TrackHysteresis
from shared_schemas.sim import ErrorBody, VehicleList, VehicleStatus
from trainer_client.sim_client import SimClient, SimClientError, SimUnavailable

Box4 = tuple[float, float, float, float]


class BoxSourceError(Exception):
    """The source cannot give boxes now (server down, camera gone, bad answer)."""


@dataclass(frozen=True, slots=True)
class BoxReading:
    box: Box4 | None
    """Normalised (x_low, y_low, x_high, y_high), or None: not seen."""
    seen_at: float
    """``time.monotonic()`` of the data this reading is made of."""


class BoxSource(Protocol):
    name: str

    def read(self) -> BoxReading:
        """The newest box; raises ``BoxSourceError`` when the source is down."""

    def close(self) -> None: ...


def _get_json(client: SimClient, path: str) -> bytes:
    try:
        status, _, data = client.request("GET", path)
    except SimUnavailable as exc:
        raise BoxSourceError(str(exc)) from exc
    if status >= 400:
        try:
            body = ErrorBody.model_validate_json(data)
        except ValueError:
            body = None
        raise BoxSourceError(str(SimClientError(status, body, data)))
    return data


def find_vehicle_env(sim_url: str) -> str:
    """The env id of the sim server's only MAVLink vehicle (``--env`` picks among several)."""
    with SimClient(sim_url, timeout_s=5.0) as client:
        vehicles = VehicleList.model_validate_json(_get_json(client, "/v1/mavlink")).vehicles
    running = [v.env_id for v in vehicles if v.running]
    if len(running) != 1:
        found = ", ".join(running) or "none"
        raise BoxSourceError(
            f"{sim_url} has {len(running)} running MAVLink vehicles ({found}): name one with --env"
        )
    return running[0]


class SimOracleBoxes:
    """The sim's oracle box for the env its MAVLink vehicle flies.

    Fresh while the env keeps stepping: a reading whose step number has not moved
    keeps the time it was first seen, so a frozen sim reads as a stalled source.
    """

    name = "sim-oracle"

    def __init__(self, sim_url: str, env_id: str, timeout_s: float = 2.0) -> None:
        self.client = SimClient(sim_url, timeout_s=timeout_s)
        self.path = f"/v1/envs/{env_id}/mavlink"
        self._last_step = -1
        self._seen_at = 0.0

    def status(self) -> VehicleStatus:
        return VehicleStatus.model_validate_json(_get_json(self.client, self.path))

    def read(self) -> BoxReading:
        status = self.status()
        if status.step != self._last_step:
            self._last_step = status.step
            self._seen_at = time.monotonic()
        o = status.observation
        box = (o.x_low, o.y_low, o.x_high, o.y_high) if o is not None and o.visible else None
        return BoxReading(box, self._seen_at)

    def close(self) -> None:
        self.client.close()


class FrameSource(Protocol):
    def grab(self) -> np.ndarray:
        """An (H, W, 3) uint8 RGB frame; raises ``BoxSourceError``."""

    def close(self) -> None: ...


class SimFrames:
    """The chaser camera's frame of a sim env, over REST (JPEG)."""

    def __init__(self, sim_url: str, env_id: str, timeout_s: float = 5.0) -> None:
        self.client = SimClient(sim_url, timeout_s=timeout_s)
        self.env_id = env_id

    def grab(self) -> np.ndarray:
        try:
            data = self.client.render(self.env_id, fmt="jpeg")
        except (SimUnavailable, SimClientError) as exc:
            raise BoxSourceError(str(exc)) from exc
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise BoxSourceError("the sim's frame did not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self.client.close()


class CameraFrames:
    """A real camera through OpenCV: ``0`` (the first device), ``/dev/video2``, an RTSP URL."""

    def __init__(self, device: str) -> None:
        self.capture = cv2.VideoCapture(int(device) if device.isdigit() else device)
        if not self.capture.isOpened():
            raise BoxSourceError(f"camera {device!r} did not open")
        self.device = device

    def grab(self) -> np.ndarray:
        ok, bgr = self.capture.read()
        if not ok or bgr is None:
            raise BoxSourceError(f"camera {self.device!r} gave no frame")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self.capture.release()


class DetectorBoxes:
    """Frames to the detector service; its box of the drone, normalised: the most
    confident, or under ``track`` a weaker one continuing the last (``BoxTrack``)."""

    name = "detector"

    def __init__(
        self,
        frames: FrameSource,
        detector_url: str,
        threshold: float | None = None,
        track: TrackHysteresis | None = None,
    ):
        from detector_service.client import DetectorClient

        self.frames = frames
        self.client = DetectorClient(detector_url)
        self.detector = TrackedDetector(self.client, track or TrackHysteresis(), threshold)

    def read(self) -> BoxReading:
        from detector_service.client import DetectorClientError

        frame = self.frames.grab()
        seen_at = time.monotonic()
        try:
            best = self.detector.box(frame)
        except DetectorClientError as exc:
            raise BoxSourceError(str(exc)) from exc
        if best is None:
            return BoxReading(None, seen_at)
        h, w = frame.shape[:2]
        return BoxReading(best.normalised(w, h), seen_at)

    def close(self) -> None:
        self.frames.close()
        self.client.close()
