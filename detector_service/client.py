"""A lean HTTP client of the detector service, for the sim's ``detector`` mode and benches.

Like ``trainer_client.sim_client``: one kept-alive HTTP/1.1 connection
(``shared_schemas.transport``; ``requests`` would add about a millisecond a call,
half the detector's budget),
bodies parsed by the ``shared_schemas`` models. Frames go as raw RGB straight from
the numpy buffer (no PNG encoding, no copy).

Retries differ from the sim client's on purpose: a detection changes nothing on
the server, so a request whose connection broke can always be sent again (the
transport's ``idempotent``). A refused
connection is retried with the ``RetryPolicy``'s backoff, a kept-alive socket the
server closed is reopened at once; a timeout is not retried (a slow server would
only be slower). Then the client raises ``DetectorUnavailable``, as it does for
any 5xx; a 4xx (the request's own fault) is a ``DetectorRequestError``.

Every request carries the shared bearer token when there is one (the ``token``
argument, by default ``CHASER_TOKEN`` from the environment, so a sim server's
detector calls send the token the sim itself was given) and, when it is made while
serving a request, that request's id (``X-Request-ID``), so the sim's and the
detector's log lines of one step share an id.

Thread safety: one instance serialises its calls on its one connection (a lock),
so sharing it between threads is safe but not parallel; give each env its own
client for concurrent frames. After a fork the child opens its own connection.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
from pydantic import BaseModel, ValidationError

from shared_schemas.auth import auth_headers, resolve_token
from shared_schemas.detector import (
    BatchDetectResponse,
    DetectedBox,
    DetectorInfo,
    DetectResponse,
)
from shared_schemas.request_ids import request_id_header
from shared_schemas.sim import ErrorBody, Health
from shared_schemas.transport import KeepAliveTransport, RetryPolicy, TransportError

M = TypeVar("M", bound=BaseModel)

RAW_RGB = "image/x-raw-rgb"


class DetectorClientError(Exception):
    """Base of the errors the detector client raises."""


class DetectorUnavailable(DetectorClientError):
    """No answer from the service (unreachable, timed out, connection lost) or a 5xx."""

    def __init__(self, url: str, reason: str) -> None:
        super().__init__(f"detector service {url} unavailable: {reason}")
        self.url = url
        self.reason = reason


class DetectorRequestError(DetectorClientError):
    """The service refused the request (4xx); ``body`` says which field or problem."""

    def __init__(self, url: str, status: int, body: ErrorBody | None, raw: bytes) -> None:
        detail = body.message if body else raw[:200].decode(errors="replace")
        super().__init__(f"detector service {url}: HTTP {status}: {detail}")
        self.url = url
        self.status = status
        self.body = body


def _frame(image_rgb: np.ndarray) -> np.ndarray:
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValueError(
            f"expected an (H, W, 3) uint8 RGB frame, got {image_rgb.shape} {image_rgb.dtype}"
        )
    return np.ascontiguousarray(image_rgb)


def _threshold(threshold: float | None) -> str:
    return "" if threshold is None else f"&threshold={threshold!r}"


class DetectorClient:
    """``DetectorClient("http://127.0.0.1:8200").detect(frame)`` → boxes in that frame's pixels."""

    def __init__(
        self,
        url: str,
        timeout_s: float = 5.0,
        retry: RetryPolicy | None = None,
        token: str | None = None,
    ) -> None:
        # A detection changes nothing on the server: any broken request may be resent.
        self.transport = KeepAliveTransport(url, timeout_s, retry, idempotent=True)
        self.url = self.transport.url
        self.timeout_s = timeout_s
        self._auth = auth_headers(resolve_token(token))

    def request(
        self,
        method: str,
        path: str,
        body: bytes | memoryview | None = None,
        content_type: str | None = None,
    ) -> tuple[int, bytes]:
        """``(status, body)`` of one request, retried as ``shared_schemas.transport`` says.

        Raises ``DetectorUnavailable`` when no answer came, or the answer was a 5xx.
        """
        headers = {"Content-Type": content_type} if content_type else {}
        headers.update(self._auth)
        headers.update(request_id_header())
        try:
            status, _, data = self.transport.send(method, path, body, headers)
        except TransportError as exc:
            raise DetectorUnavailable(self.url, exc.reason) from exc
        if status >= 500:
            error = self._error_body(data)
            detail = error.message if error else data[:200].decode(errors="replace")
            raise DetectorUnavailable(self.url, f"HTTP {status}: {detail}")
        if status >= 400:
            raise DetectorRequestError(self.url, status, self._error_body(data), data)
        return status, data

    @staticmethod
    def _error_body(data: bytes) -> ErrorBody | None:
        try:
            return ErrorBody.model_validate_json(data)
        except ValidationError:
            return None

    def _call(
        self,
        method: str,
        path: str,
        model: type[M],
        body: bytes | memoryview | None = None,
        content_type: str | None = None,
    ) -> M:
        _, data = self.request(method, path, body, content_type)
        try:
            return model.model_validate_json(data)
        except ValidationError as exc:
            raise DetectorUnavailable(
                self.url, f"answer is not a {model.__name__} (another service on this port?)"
            ) from exc

    # ---- API ------------------------------------------------------------------------

    def health(self) -> Health:
        return self._call("GET", "/healthz", Health)

    def info(self) -> DetectorInfo:
        return self._call("GET", "/v1/info", DetectorInfo)

    def detect_response(
        self, image_rgb: np.ndarray, threshold: float | None = None
    ) -> DetectResponse:
        """The whole answer for one (H, W, 3) uint8 RGB frame, sent as raw RGB."""
        frame = _frame(image_rgb)
        height, width = frame.shape[:2]
        path = f"/v1/detect?width={width}&height={height}{_threshold(threshold)}"
        return self._call("POST", path, DetectResponse, frame.data.cast("B"), RAW_RGB)

    def detect(self, image_rgb: np.ndarray, threshold: float | None = None) -> list[DetectedBox]:
        """Boxes (pixels of ``image_rgb``, clipped to it), most confident first."""
        return self.detect_response(image_rgb, threshold).boxes

    def best_box(
        self, image_rgb: np.ndarray, threshold: float | None = None
    ) -> tuple[tuple[float, float, float, float], float] | None:
        """The most confident box and its confidence, or ``None`` when nothing is found."""
        boxes = self.detect(image_rgb, threshold)
        if not boxes:
            return None
        b = boxes[0]
        return (b.x_low, b.y_low, b.x_high, b.y_high), b.confidence

    def detect_encoded(
        self, data: bytes, media_type: str, threshold: float | None = None
    ) -> DetectResponse:
        """The answer for a PNG or JPEG file's bytes (``media_type`` image/png, image/jpeg)."""
        path = f"/v1/detect?{_threshold(threshold)[1:]}" if threshold is not None else "/v1/detect"
        return self._call("POST", path, DetectResponse, data, media_type)

    def detect_batch(
        self, images_rgb: Sequence[np.ndarray] | np.ndarray, threshold: float | None = None
    ) -> BatchDetectResponse:
        """Answers for frames of one size in one request (``POST /v1/detect/batch``)."""
        if len(images_rgb) == 0:
            raise ValueError("detect_batch needs at least one frame")
        frames = np.ascontiguousarray(np.stack([_frame(img) for img in images_rgb]))
        count, height, width = frames.shape[:3]
        path = (
            f"/v1/detect/batch?count={count}&width={width}&height={height}{_threshold(threshold)}"
        )
        return self._call("POST", path, BatchDetectResponse, frames.data.cast("B"), RAW_RGB)

    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> DetectorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
