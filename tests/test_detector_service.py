"""The detector service over a real loopback server, its client, its image checks.

One server is started for the module with ``LocalDetectorServer`` on a free port,
serving a freshly initialised (seeded) ``CenterNet`` saved to a temp dir, with tight
limits (2 MiB bodies, 400 000 pixels, batches of 8) so the 413 cases stay cheap.
An untrained head scores every cell near its 0.01 prior, so ``LOW`` (0.005) yields
boxes and the default 0.3 yields none: enough to check thresholds and that the
service answers exactly what the in-process ``Detector`` does.

Malformed requests go through raw ``http.client`` on their own connection, so the
bytes and headers are exactly what the test wrote. The last test checks the server
never answered a 500 and still works, so keep it last.
"""

from __future__ import annotations

import hashlib
import http.client
import http.server
import json
import struct
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from http_helpers import Reply, metric, metrics_text, raw

from chaser.cli import main as chaser_main
from detector_service.client import (
    DetectorClient,
    DetectorRequestError,
    DetectorUnavailable,
)
from detector_service.errors import BadImage, ImageTooLarge
from detector_service.images import decode_encoded, jpeg_size, png_size
from detector_service.local_server import LocalDetectorServer
from detector_service.model import Detector, load_weights
from detector_service.serve import server as http_server
from detector_service.service import clip
from detector_service.settings import DetectorServerSettings
from shared_schemas.detector import BatchDetectResponse, DetectResponse
from shared_schemas.openapi import DETECTOR_ROUTES, build_openapi, flask_rule
from shared_schemas.sim import ErrorBody
from shared_schemas.version import PACKAGE_VERSION, PROTOCOL_VERSION
from trainer_client.local_server import free_port
from trainer_client.sim_client import RetryPolicy

JSON = "application/json"
RAW = "application/octet-stream"
TIMEOUT_S = 10.0
LOW = 0.005
MAX_BODY = 2 << 20
MAX_PIXELS = 400_000
MAX_BATCH = 8
SERVER_ARGS = [
    # float32: the answers are compared with the in-process detector's to 1e-4, and
    # these untrained weights' confidences tie in bfloat16 (the quality tests serve
    # the shipped weights in ``auto``).
    "--precision",
    "fp32",
    # ONNX Runtime in the workers, PyTorch in the reference detector (``detector``):
    # the answers compared to 1e-4 are the two runtimes' as well.
    "--runtime",
    "onnxruntime",
    "--max-body",
    str(MAX_BODY),
    "--max-pixels",
    str(MAX_PIXELS),
    "--max-batch",
    str(MAX_BATCH),
]


# ---- plumbing ---------------------------------------------------------------------------


def assert_error(
    reply: Reply, status: int, error: str | None = None, names: str | None = None
) -> ErrorBody:
    """``reply`` is an ErrorBody with this status (and code), naming ``names`` somewhere."""
    assert reply.status == status, (reply.status, reply.body[:300])
    assert reply.headers.get("content-type", "").startswith(JSON), reply.headers
    body = ErrorBody.model_validate_json(reply.body)
    assert body.status == status
    assert body.message
    if error is not None:
        assert body.error == error, body
    if names is not None:
        in_details = any(names in d.loc for d in body.details)
        assert in_details or names in body.message, body
    return body


def frame(width: int = 160, height: int = 120, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def png(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return bytes(data)


def jpeg(rgb: np.ndarray, progressive: bool = False) -> bytes:
    flags = [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)]
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), flags)
    assert ok
    return bytes(data)


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (
        struct.pack(">I", len(payload))
        + kind
        + payload
        + struct.pack(">I", zlib.crc32(kind + payload))
    )


def bomb_png(width: int, height: int) -> bytes:
    """A real, valid all-black ``width`` x ``height`` PNG: tiny on the wire, huge decoded."""
    z = zlib.compressobj(9)
    row = b"\x00" * (1 + width * 3)  # filter byte + RGB
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", idat)
        + png_chunk(b"IEND", b"")
    )


def lying_jpeg(width: int, height: int) -> bytes:
    """A small real JPEG whose frame header claims ``width`` x ``height``."""
    data = bytearray(jpeg(frame(32, 24)))
    i = data.index(b"\xff\xc0")
    data[i + 5 : i + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def expected_boxes(
    detector: Detector, rgb: np.ndarray, threshold: float
) -> list[tuple[float, ...]]:
    """What the service should answer: the in-process detector's boxes, clipped."""
    height, width = rgb.shape[:2]
    boxes = clip(detector.detect(rgb, threshold), width, height)
    return [(b.x_low, b.y_low, b.x_high, b.y_high, b.confidence) for b in boxes]


def as_tuples(response: DetectResponse) -> list[tuple[float, ...]]:
    return [(b.x_low, b.y_low, b.x_high, b.y_high, b.confidence) for b in response.boxes]


def assert_same_boxes(got: list[tuple[float, ...]], want: list[tuple[float, ...]]) -> None:
    assert len(got) == len(want), (got, want)
    for g, w in zip(got, want, strict=True):
        assert g == pytest.approx(w, rel=1e-4, abs=1e-4)


# ---- fixtures: a real server ---------------------------------------------------------------


@pytest.fixture(scope="module")
def weights(fresh_weights: Path) -> Path:
    return fresh_weights


@pytest.fixture(scope="module")
def detector(weights: Path) -> Detector:
    return Detector(load_weights(weights), precision="fp32", runtime="torch")


@pytest.fixture(scope="module")
def server(weights: Path) -> Iterator[LocalDetectorServer]:
    s = LocalDetectorServer(weights, SERVER_ARGS, log_path=weights.with_suffix(".log"))
    try:
        s.start()
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def client(server: LocalDetectorServer) -> Iterator[DetectorClient]:
    with DetectorClient(server.url, timeout_s=TIMEOUT_S) as c:
        yield c


# ---- 1. service endpoints ------------------------------------------------------------------


def test_healthz_and_request_ids(server: LocalDetectorServer) -> None:
    reply = raw(server.url, "GET", "/healthz")
    assert reply.status == 200
    assert reply.json() == {"status": "ok"}
    assert len(reply.headers["x-request-id"]) == 32  # made by the server
    echoed = raw(server.url, "GET", "/healthz", headers={"X-Request-ID": "trace-42"})
    assert echoed.headers["x-request-id"] == "trace-42"
    odd = raw(server.url, "GET", "/healthz", headers={"X-Request-ID": "a b<c>"})
    assert odd.headers["x-request-id"] != "a b<c>"


def test_info_describes_model_limits_and_worker(server: LocalDetectorServer, weights: Path) -> None:
    reply = raw(server.url, "GET", "/v1/info")
    assert reply.status == 200
    info = reply.json()
    assert info["service"] == "chaser-detector"
    assert info["version"] == PACKAGE_VERSION
    assert info["protocol_version"] == PROTOCOL_VERSION
    assert info["classes"] == ["drone"]
    assert info["model"]["weights"] == weights.name
    assert info["model"]["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    assert info["model"]["train_size"] == [320, 240]
    assert info["model"]["default_threshold"] == 0.3
    assert info["model"]["edge_head"] is False  # these weights have none
    assert info["model"]["crop_stage"] is False
    assert info["model"]["precision"] == "fp32"  # --precision fp32 reached the worker
    assert info["model"]["runtime"] == "onnxruntime"  # and --runtime
    assert set(info["input_types"]) == {"image/png", "image/jpeg", RAW, "image/x-raw-rgb"}
    assert info["limits"] == {
        "max_body_bytes": MAX_BODY,
        "max_pixels": MAX_PIXELS,
        "max_batch": MAX_BATCH,
    }
    assert info["torch_threads"] == 1  # set inside the worker, not inherited


def test_openapi_document_and_served_routes_match_the_table(server: LocalDetectorServer) -> None:
    reply = raw(server.url, "GET", "/openapi.json")
    assert reply.status == 200
    doc = reply.json()
    assert doc["openapi"] == "3.1.0"
    documented = {(path, method) for path, ops in doc["paths"].items() for method in ops}
    assert documented == {(r.path, r.method) for r in DETECTOR_ROUTES}
    detect = doc["paths"]["/v1/detect"]["post"]
    assert set(detect["requestBody"]["content"]) == {
        "image/png",
        "image/jpeg",
        RAW,
        "image/x-raw-rgb",
    }
    assert {p["name"] for p in detect["parameters"]} == {"threshold", "width", "height"}
    batch = {
        p["name"]: p["required"] for p in doc["paths"]["/v1/detect/batch"]["post"]["parameters"]
    }
    assert batch == {"threshold": False, "width": True, "height": True, "count": True}
    defined = set(doc["components"]["schemas"])
    refs = {part.split('"')[0] for part in reply.body.decode().split("#/components/schemas/")[1:]}
    assert refs <= defined

    # Every documented operation answers its success status with its media type.
    image = frame()
    bodies = {
        "/v1/detect": (png(image), "image/png", ""),
        "/v1/detect/batch": (image.tobytes(), RAW, "?count=1&width=160&height=120"),
    }
    for route in DETECTOR_ROUTES:
        body, content_type, query = bodies.get(route.path, (None, None, ""))
        reply = raw(server.url, route.method.upper(), route.path + query, body, content_type)
        assert reply.status == route.status, (route.path, reply.body[:200])
        assert reply.headers["content-type"].startswith(route.content), route.path
    text = metrics_text(server.url)
    for route in DETECTOR_ROUTES:
        label = f'chaser_detector_requests_total{{route="{flask_rule(route.path)}",status="200"}}'
        assert label in text, label


def test_metrics_count_frames(server: LocalDetectorServer, client: DetectorClient) -> None:
    before = metric(metrics_text(server.url), "chaser_detector_frames_total")
    client.detect(frame())
    assert metric(metrics_text(server.url), "chaser_detector_frames_total") == before + 1
    client.detect_batch([frame(seed=i) for i in range(3)])
    assert metric(metrics_text(server.url), "chaser_detector_frames_total") == before + 4


# ---- 2. detection ------------------------------------------------------------------------


def test_raw_rgb_answer_is_the_in_process_detectors(
    client: DetectorClient, detector: Detector
) -> None:
    image = frame(seed=1)
    response = client.detect_response(image, threshold=LOW)
    assert (response.width, response.height) == (160, 120)
    assert response.latency_ms > 0
    want = expected_boxes(detector, image, LOW)
    assert want, "the fixture's weights should give boxes at the low threshold"
    assert_same_boxes(as_tuples(response), want)
    confidences = [b.confidence for b in response.boxes]
    assert confidences == sorted(confidences, reverse=True)
    for b in response.boxes:
        assert 0 <= b.x_low < b.x_high <= 160 and 0 <= b.y_low < b.y_high <= 120
        assert b.label == "drone"
        assert b.confidence >= LOW


@pytest.mark.parametrize("content_type", [RAW, "image/x-raw-rgb"])
def test_both_raw_media_types(
    server: LocalDetectorServer, detector: Detector, content_type: str
) -> None:
    image = frame(320, 240, seed=2)
    reply = raw(
        server.url,
        "POST",
        f"/v1/detect?width=320&height=240&threshold={LOW}",
        image.tobytes(),
        content_type,
    )
    assert reply.status == 200, reply.body[:300]
    response = DetectResponse.model_validate_json(reply.body)
    assert (response.width, response.height) == (320, 240)
    assert_same_boxes(as_tuples(response), expected_boxes(detector, image, LOW))


def test_png_gives_the_same_boxes_as_raw(client: DetectorClient, detector: Detector) -> None:
    image = frame(seed=3)
    response = client.detect_encoded(png(image), "image/png", threshold=LOW)
    assert (response.width, response.height) == (160, 120)
    assert_same_boxes(as_tuples(response), as_tuples(client.detect_response(image, LOW)))


@pytest.mark.parametrize("progressive", [False, True])
def test_jpeg_is_decoded_as_rgb(
    client: DetectorClient, detector: Detector, progressive: bool
) -> None:
    data = jpeg(frame(seed=4), progressive)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert bgr is not None
    decoded = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    response = client.detect_encoded(data, "image/jpeg", threshold=LOW)
    assert (response.width, response.height) == (160, 120)
    assert_same_boxes(as_tuples(response), expected_boxes(detector, decoded, LOW))


def test_threshold_filters_boxes(client: DetectorClient) -> None:
    image = frame(seed=5)
    low = client.detect(image, threshold=LOW)
    assert low
    middle = sorted(b.confidence for b in low)[len(low) // 2]
    high = client.detect(image, threshold=middle)
    assert 0 < len(high) < len(low) or len(high) == len(low) == 1
    assert all(b.confidence >= middle for b in high)
    assert client.detect(image) == []  # the model's default 0.3 is far above an untrained head
    assert client.best_box(image) is None
    best = client.best_box(image, threshold=LOW)
    assert best is not None
    assert best[1] == low[0].confidence
    assert best[0] == (low[0].x_low, low[0].y_low, low[0].x_high, low[0].y_high)


def test_batch_answers_each_frame_in_order(client: DetectorClient, detector: Detector) -> None:
    images = [frame(seed=10 + i) for i in range(4)]
    response = client.detect_batch(images, threshold=LOW)
    assert len(response.results) == 4
    assert response.latency_ms > 0
    for image, result in zip(images, response.results, strict=True):
        assert (result.width, result.height) == (160, 120)
        assert_same_boxes(as_tuples(result), expected_boxes(detector, image, LOW))
    assert as_tuples(response.results[0]) != as_tuples(response.results[1])


def test_batch_over_raw_http(server: LocalDetectorServer) -> None:
    stack = np.stack([frame(64, 48, seed=i) for i in range(MAX_BATCH)])
    reply = raw(
        server.url,
        "POST",
        f"/v1/detect/batch?count={MAX_BATCH}&width=64&height=48&threshold={LOW}",
        stack.tobytes(),
        "image/x-raw-rgb",
    )
    assert reply.status == 200, reply.body[:300]
    response = BatchDetectResponse.model_validate_json(reply.body)
    assert [(r.width, r.height) for r in response.results] == [(64, 48)] * MAX_BATCH


def test_client_is_safe_to_share_between_threads(client: DetectorClient) -> None:
    images = [frame(seed=20 + i) for i in range(4)]
    want = [client.detect(img, LOW) for img in images]
    got: dict[int, list[Any]] = {}
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            got[k] = [client.detect(images[k], LOW) for _ in range(5)]
        except BaseException as exc:  # reported below, not lost in the thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors, errors
    assert all(not t.is_alive() for t in threads)
    for k in range(4):
        assert got[k] == [want[k]] * 5


# ---- 3. bad input: every one a 4xx ErrorBody -----------------------------------------------


def _truncated_png() -> bytes:
    data = png(frame(seed=6))
    return data[: len(data) // 2]


def _corrupt_png() -> bytes:
    data = bytearray(png(frame(seed=7)))
    start = data.index(b"IDAT") + 20
    data[start : start + 200] = bytes(200)  # wrecks the deflate stream and its CRC
    return bytes(data)


def _truncated_jpeg() -> bytes:
    data = jpeg(frame(seed=8))
    return data[: len(data) * 2 // 3]


BAD_DETECT: list[tuple[str, str, bytes, str | None, int, str, str | None]] = [
    # (case, query, body, content type, status, error code, named in the answer)
    ("empty png", "", b"", "image/png", 400, "empty_body", "empty"),
    ("empty raw", "?width=160&height=120", b"", RAW, 400, "empty_body", "empty"),
    ("truncated png", "", _truncated_png(), "image/png", 400, "bad_image", "truncated PNG"),
    ("png cut in its header", "", png(frame())[:20], "image/png", 400, "bad_image", "IHDR"),
    ("corrupt png data", "", _corrupt_png(), "image/png", 400, "bad_image", "corrupt PNG"),
    ("truncated jpeg", "", _truncated_jpeg(), "image/jpeg", 400, "bad_image", "truncated JPEG"),
    ("jpeg cut in its header", "", jpeg(frame())[:6], "image/jpeg", 400, "bad_image", "JPEG"),
    ("text as png", "", b"hello, world", "image/png", 400, "bad_image", "not a PNG"),
    ("json as jpeg", "", b'{"image": 1}', "image/jpeg", 400, "bad_image", "JSON"),
    ("png sent as jpeg", "", png(frame()), "image/jpeg", 400, "bad_image", "it is a PNG"),
    ("text/plain", "", b"abc", "text/plain", 415, "unsupported_media_type", "image/png"),
    ("json body", "", b"{}", JSON, 415, "unsupported_media_type", "image/png"),
    ("no content type", "", png(frame()), None, 415, "unsupported_media_type", "no content type"),
    ("raw without width", "?height=120", frame().tobytes(), RAW, 422, "bad_shape", "width"),
    ("raw without shape", "", frame().tobytes(), RAW, 422, "bad_shape", "height"),
    (
        "raw short body",
        "?width=160&height=120",
        frame().tobytes()[:-3],
        RAW,
        422,
        "bad_shape",
        "width",
    ),
    (
        "raw long body",
        "?width=160&height=120",
        frame().tobytes() + b"x",
        RAW,
        422,
        "bad_shape",
        "height",
    ),
    (
        "raw shape swapped",
        "?width=120&height=159",
        frame().tobytes(),
        RAW,
        422,
        "bad_shape",
        "width",
    ),
    ("width zero", "?width=0&height=120", frame().tobytes(), RAW, 422, "validation_error", "width"),
    ("width not a number", "?width=abc&height=120", b"x", RAW, 422, "validation_error", "width"),
    ("width with a png", "?width=160", png(frame()), "image/png", 422, "bad_shape", "width"),
    (
        "unknown parameter",
        "?colour=red",
        png(frame()),
        "image/png",
        422,
        "validation_error",
        "colour",
    ),
    (
        "threshold 0",
        "?threshold=0",
        png(frame()),
        "image/png",
        422,
        "validation_error",
        "threshold",
    ),
    (
        "threshold 1",
        "?threshold=1",
        png(frame()),
        "image/png",
        422,
        "validation_error",
        "threshold",
    ),
    (
        "threshold < 0",
        "?threshold=-0.2",
        png(frame()),
        "image/png",
        422,
        "validation_error",
        "threshold",
    ),
    (
        "threshold > 1",
        "?threshold=1.5",
        png(frame()),
        "image/png",
        422,
        "validation_error",
        "threshold",
    ),
    (
        "threshold nan",
        "?threshold=nan",
        png(frame()),
        "image/png",
        422,
        "validation_error",
        "threshold",
    ),
    (
        "threshold inf",
        "?threshold=inf",
        png(frame()),
        "image/png",
        422,
        "validation_error",
        "threshold",
    ),
    (
        "threshold text",
        "?threshold=high",
        png(frame()),
        "image/png",
        422,
        "validation_error",
        "threshold",
    ),
    (
        "raw over max pixels",
        "?width=1000&height=1000",
        b"x" * 64,
        RAW,
        413,
        "image_too_large",
        "400000",
    ),
    ("50 MP png", "", bomb_png(8660, 5774), "image/png", 413, "image_too_large", "8660x5774"),
    (
        "real png over max pixels",
        "",
        png(np.zeros((700, 700, 3), np.uint8)),
        "image/png",
        413,
        "image_too_large",
        "700x700",
    ),
    (
        "50 MP jpeg header",
        "",
        lying_jpeg(8660, 5774),
        "image/jpeg",
        413,
        "image_too_large",
        "8660x5774",
    ),
    (
        "body over max bytes",
        "?width=1024&height=700",
        bytes(MAX_BODY + 1),
        RAW,
        413,
        "request_entity_too_large",
        None,
    ),
]


@pytest.mark.parametrize(
    ("query", "body", "content_type", "status", "error", "names"),
    [case[1:] for case in BAD_DETECT],
    ids=[case[0] for case in BAD_DETECT],
)
def test_bad_detect_requests_are_4xx_and_harmless(
    server: LocalDetectorServer,
    client: DetectorClient,
    query: str,
    body: bytes,
    content_type: str | None,
    status: int,
    error: str,
    names: str | None,
) -> None:
    assert_error(
        raw(server.url, "POST", "/v1/detect" + query, body, content_type), status, error, names
    )
    assert client.detect_response(frame(seed=9), LOW).boxes  # the next request is unharmed


def test_chunked_body_over_the_limit_is_413(server: LocalDetectorServer) -> None:
    chunks = (bytes(256 << 10) for _ in range(MAX_BODY // (256 << 10) + 1))
    reply = raw(server.url, "POST", "/v1/detect?width=1024&height=700", chunks, RAW)
    assert_error(reply, 413, "request_entity_too_large")


BAD_BATCH: list[tuple[str, str, bytes, str | None, int, str, str]] = [
    (
        "count mismatch",
        "?count=3&width=160&height=120",
        frame().tobytes() * 2,
        RAW,
        422,
        "bad_shape",
        "count",
    ),
    (
        "count over max",
        f"?count={MAX_BATCH + 1}&width=4&height=4",
        bytes(48 * (MAX_BATCH + 1)),
        RAW,
        422,
        "batch_too_large",
        "count",
    ),
    ("count zero", "?count=0&width=4&height=4", b"x", RAW, 422, "validation_error", "count"),
    ("count missing", "?width=4&height=4", bytes(48), RAW, 422, "validation_error", "count"),
    ("height missing", "?count=1&width=4", bytes(48), RAW, 422, "validation_error", "height"),
    (
        "png to batch",
        "?count=1&width=160&height=120",
        png(frame()),
        "image/png",
        415,
        "unsupported_media_type",
        "raw RGB",
    ),
    ("empty batch body", "?count=1&width=4&height=4", b"", RAW, 400, "empty_body", "empty"),
    (
        "batch bad threshold",
        "?count=1&width=4&height=4&threshold=2",
        bytes(48),
        RAW,
        422,
        "validation_error",
        "threshold",
    ),
    (
        "batch frame over max pixels",
        "?count=1&width=800&height=600",
        bytes(48),
        RAW,
        413,
        "image_too_large",
        "800x600",
    ),
]


@pytest.mark.parametrize(
    ("query", "body", "content_type", "status", "error", "names"),
    [case[1:] for case in BAD_BATCH],
    ids=[case[0] for case in BAD_BATCH],
)
def test_bad_batch_requests_are_4xx(
    server: LocalDetectorServer,
    client: DetectorClient,
    query: str,
    body: bytes,
    content_type: str | None,
    status: int,
    error: str,
    names: str,
) -> None:
    reply = raw(server.url, "POST", "/v1/detect/batch" + query, body, content_type)
    assert_error(reply, status, error, names)
    assert len(client.detect_batch([frame(), frame(seed=1)]).results) == 2


def test_unknown_route_and_wrong_method(server: LocalDetectorServer) -> None:
    assert_error(raw(server.url, "GET", "/v1/nope"), 404, "not_found")
    assert_error(raw(server.url, "POST", "/v2/detect", b"x", RAW), 404, "not_found")
    wrong = raw(server.url, "GET", "/v1/detect")
    assert_error(wrong, 405, "method_not_allowed")
    assert "POST" in wrong.headers["allow"]


# ---- 4. the client's errors ----------------------------------------------------------------


def test_client_raises_request_error_for_4xx_and_keeps_its_connection(
    client: DetectorClient,
) -> None:
    with pytest.raises(DetectorRequestError) as caught:
        client.detect_encoded(b"not a png", "image/png")
    assert caught.value.status == 400
    assert caught.value.body is not None and caught.value.body.error == "bad_image"
    assert client.url in str(caught.value)
    with pytest.raises(DetectorRequestError) as too_big:
        client.detect(np.zeros((1000, 1000, 3), np.uint8))
    assert too_big.value.status == 413
    assert client.detect(frame(), LOW)  # same client, next request fine


def test_client_refuses_frames_that_are_not_rgb_uint8(client: DetectorClient) -> None:
    for bad in (np.zeros((4, 4), np.uint8), np.zeros((4, 4, 4), np.uint8), np.zeros((4, 4, 3))):
        with pytest.raises(ValueError, match="uint8 RGB"):
            client.detect(bad)


def test_client_names_the_url_when_nothing_listens() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    retry = RetryPolicy(attempts=2, backoff_s=0.01)
    with (
        DetectorClient(url, timeout_s=2.0, retry=retry) as c,
        pytest.raises(DetectorUnavailable) as caught,
    ):
        c.detect(frame())
    assert url in str(caught.value)
    assert caught.value.url == url


def test_client_treats_5xx_as_unavailable() -> None:
    class Failing(http.server.BaseHTTPRequestHandler):
        def do_POST(self) -> None:
            self.rfile.read(int(self.headers["Content-Length"]))
            body = ErrorBody(error="internal_error", message="boom", status=500).model_dump_json()
            self.send_response(500)
            self.send_header("Content-Type", JSON)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body.encode())

        def log_message(self, *args: object) -> None:
            pass

    httpd = http.server.HTTPServer(("127.0.0.1", 0), Failing)
    thread = threading.Thread(target=httpd.handle_request, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{httpd.server_address[1]}"
    try:
        with DetectorClient(url, timeout_s=5.0) as c, pytest.raises(DetectorUnavailable) as caught:
            c.detect(frame())
        assert url in str(caught.value) and "HTTP 500: boom" in str(caught.value)
    finally:
        thread.join(timeout=5)
        httpd.server_close()


def test_client_reconnects_after_the_server_closes_an_idle_connection(
    server: LocalDetectorServer,
) -> None:
    with DetectorClient(server.url, timeout_s=TIMEOUT_S) as c:
        c.health()
        conn = c.transport.connection()
        assert conn.sock is not None
        conn.sock.shutdown(2)  # as the server's keep-alive timeout would
        assert c.health().status == "ok"


# ---- 5. pieces without a server ------------------------------------------------------------


def test_header_sizes_match_the_encoders() -> None:
    image = frame(77, 33)
    assert png_size(png(image)) == (77, 33)
    assert jpeg_size(jpeg(image)) == (77, 33)
    assert jpeg_size(jpeg(image, progressive=True)) == (77, 33)


def test_default_limits_refuse_a_50_megapixel_png_before_decoding() -> None:
    limit = DetectorServerSettings().max_pixels
    assert 1920 * 1080 <= limit < 50_000_000
    with pytest.raises(ImageTooLarge, match="8660x5774"):
        decode_encoded(bomb_png(8660, 5774), "image/png", limit)
    with pytest.raises(BadImage):
        decode_encoded(b"\x89PNG\r\n\x1a\n" + bytes(30), "image/png", limit)


def test_defaults_bind_loopback_one_worker_one_torch_thread() -> None:
    settings = DetectorServerSettings()
    assert settings.host == "127.0.0.1"
    assert settings.port == 8200
    assert settings.torch_threads == 1
    http, _ = http_server(settings.model_copy(update={"workers": 3, "threads": 2}))
    assert (http.bind_addr, http.bind_port) == ("127.0.0.1", 8200)
    assert (http.workers, http.blocking_threads) == (3, 2)


def test_serve_refuses_missing_weights_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "none.pt"
    code = chaser_main(["detector", "serve", "--weights", str(missing), "--port", "0"])
    assert code == 2
    assert "no such weights file" in capsys.readouterr().err


def test_openapi_cli_prints_the_detector_document(capsys: pytest.CaptureFixture[str]) -> None:
    assert chaser_main(["detector", "openapi"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == json.loads(
        json.dumps(build_openapi("chaser detector service", PACKAGE_VERSION, DETECTOR_ROUTES))
    )


# ---- last: the server survived everything above --------------------------------------------


def test_no_request_above_was_a_500_and_the_server_still_answers(
    server: LocalDetectorServer, client: DetectorClient
) -> None:
    text = metrics_text(server.url)
    assert 'status="500"' not in text
    assert 'status="400"' in text and 'status="413"' in text and 'status="422"' in text
    assert server.process is not None and server.process.poll() is None
    assert client.detect(frame(), LOW)
