"""The detector service's HTTP API: a thin Flask shell over ``DetectorService``.

Images arrive as the raw body (PNG, JPEG or raw RGB, see ``shared_schemas.detector``);
query strings are validated by the ``shared_schemas`` models and answers serialised
by them; every error leaves as an ``ErrorBody`` through the handlers shared with the
sim (``shared_schemas.responses``) plus the one for ``ServiceError`` below.
"""

from __future__ import annotations

import logging
import time

import orjson
import torch
from flask import Flask, Response, request

from detector_service.errors import BatchTooLarge, ServiceError, UnsupportedMediaType
from detector_service.images import decode_body, decode_raw
from detector_service.metrics import DetectorMetrics
from detector_service.service import DetectorService
from detector_service.settings import DetectorServerSettings
from shared_schemas.auth import HEALTH_PATH, install_bearer_auth
from shared_schemas.detector import (
    DETECTOR_CLASSES,
    IMAGE_TYPES,
    RAW_TYPES,
    BatchDetectQuery,
    BatchDetectResponse,
    DetectorInfo,
    DetectorLimits,
    DetectQuery,
)
from shared_schemas.openapi import DETECTOR_ROUTES, build_openapi
from shared_schemas.request_ids import (
    REQUEST_ID,
    REQUEST_ID_PATTERN,
    install_request_context,
)
from shared_schemas.responses import (
    JSON,
    error_response,
    install_error_handlers,
    json_response,
    read_body,
)
from shared_schemas.sim import Health
from shared_schemas.version import PACKAGE_VERSION, PROTOCOL_VERSION

log = logging.getLogger("chaser.detector")

__all__ = ["REQUEST_ID", "REQUEST_ID_PATTERN", "create_app"]
RAW_LAYOUT = "H x W x 3 uint8, row-major, R G B per pixel, no header; shape in the query"


def create_app(
    settings: DetectorServerSettings | None = None, service: DetectorService | None = None
) -> Flask:
    """The app of one worker; sets this process's torch thread count first."""
    settings = settings or DetectorServerSettings()
    torch.set_num_threads(settings.torch_threads)
    service = service or DetectorService.from_file(
        settings.weights,
        settings.edge_head,
        settings.crop_stage,
        settings.precision,
        settings.runtime,
    )
    service.detector.warm_up(*service.model_info.train_size)  # before the first request
    app = Flask("chaser_detector")
    app.config["MAX_CONTENT_LENGTH"] = settings.max_body_bytes
    app.extensions["chaser_detector"] = service
    metrics = DetectorMetrics()
    openapi = build_openapi("chaser detector service", PACKAGE_VERSION, DETECTOR_ROUTES)
    limits = DetectorLimits(
        max_body_bytes=settings.max_body_bytes,
        max_pixels=settings.max_pixels,
        max_batch=settings.max_batch,
    )

    # ---- cross-cutting ----------------------------------------------------------------

    access_log = logging.getLogger(f"{log.name}.access") if settings.access_log else None
    install_request_context(app, metrics.observe, access_log)
    install_bearer_auth(app, settings.token_value, public=(HEALTH_PATH,))

    @app.errorhandler(ServiceError)
    def _service_error(exc: ServiceError) -> Response:
        return error_response(exc.code, str(exc), exc.status, exc.details)

    install_error_handlers(app, log)

    # ---- service --------------------------------------------------------------------

    @app.get("/healthz")
    def healthz() -> Response:
        return json_response(Health())

    @app.get("/v1/info")
    def info() -> Response:
        return json_response(
            DetectorInfo(
                service="chaser-detector",
                version=PACKAGE_VERSION,
                protocol_version=PROTOCOL_VERSION,
                model=service.model_info,
                classes=list(DETECTOR_CLASSES),
                input_types=list(IMAGE_TYPES),
                raw_layout=RAW_LAYOUT,
                limits=limits,
                torch_threads=torch.get_num_threads(),
            )
        )

    @app.get("/openapi.json")
    def openapi_doc() -> Response:
        return Response(orjson.dumps(openapi), mimetype=JSON)

    @app.get("/metrics")
    def metrics_text() -> Response:
        return Response(metrics.render(), mimetype="text/plain; version=0.0.4")

    # ---- detection ------------------------------------------------------------------

    @app.post("/v1/detect")
    def detect() -> Response:
        data = read_body(settings.max_body_bytes)
        query = DetectQuery.model_validate(request.args.to_dict())
        started = time.perf_counter()
        frame = decode_body(data, request.mimetype, query.width, query.height, settings.max_pixels)
        answers, inference_s = service.detect(frame[None], query.threshold, started)
        _count(metrics, len(answers), sum(len(a.boxes) for a in answers), inference_s)
        return json_response(answers[0])

    @app.post("/v1/detect/batch")
    def detect_batch() -> Response:
        data = read_body(settings.max_body_bytes)
        query = BatchDetectQuery.model_validate(request.args.to_dict())
        if query.count > settings.max_batch:
            raise BatchTooLarge(query.count, settings.max_batch)
        if request.mimetype not in RAW_TYPES:
            raise UnsupportedMediaType(
                f"send the frames as raw RGB ({' or '.join(RAW_TYPES)}), back to back "
                f"(got {request.mimetype or 'no content type'!r})"
            )
        started = time.perf_counter()
        frames = decode_raw(data, query.width, query.height, settings.max_pixels, query.count)
        answers, inference_s = service.detect(frames, query.threshold, started)
        _count(metrics, len(answers), sum(len(a.boxes) for a in answers), inference_s)
        latency_ms = (time.perf_counter() - started) * 1e3
        return json_response(
            BatchDetectResponse.model_construct(results=answers, latency_ms=latency_ms)
        )

    return app


def _count(metrics: DetectorMetrics, frames: int, boxes: int, inference_s: float) -> None:
    metrics.frames.inc(frames)
    metrics.boxes.inc(boxes)
    metrics.inference.observe(inference_s)
