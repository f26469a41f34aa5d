"""The two step routes, ``POST /v1/envs/{id}/step`` and ``POST /v1/step``, served as
plain WSGI in front of the Flask app.

Why: a training step is one small request, and Flask's per-request machinery (the
request and app contexts, URL matching, the hooks, a ``Response`` object and its
header list) cost nearly as much as the env step itself. Measured in one process on the
2-core dev machine (direct WSGI calls, alternating rounds of 300 steps): the Flask
route added 520-670 µs to a ~600-900 µs env step, a plain WSGI function doing the
same work 94-223 µs; over HTTP, ``bench/sim_throughput.py`` compares the two. Part
of the difference is the env itself, which runs slower after Flask's many
short-lived objects have churned the caches and the garbage collector.

What stays the same as every other route: the models, the bearer-token check
(``auth.refusal``), the request id (echoed in ``X-Request-ID``, set for the log lines
and for the sim's calls to the detector), the metrics and the access-log line, the
MessagePack negotiation, and every error body (built by the same functions that
Flask's error handlers call). What this layer leaves to Flask: every other request,
and any step request without a usable ``Content-Length`` (chunked, or over the body
limit), which Flask reads or refuses as it always did. The step logic itself lives
once, in ``Steps``, and Flask's two step routes call it too.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from typing import Any

from flask import Response
from pydantic import BaseModel, ValidationError
from werkzeug.exceptions import ClientDisconnected, HTTPException
from werkzeug.http import HTTP_STATUS_CODES

from shared_schemas.auth import refusal
from shared_schemas.request_ids import (
    REQUEST_ID,
    accept_request_id,
    current_request_id,
    log_access,
)
from shared_schemas.responses import http_answer, invalid_answer, unexpected_answer
from shared_schemas.sim import BatchStepRequest, BatchStepResponse, StepRequest, StepResult
from sim_server.errors import (
    DetectorUnavailable,
    EpisodeOver,
    InvalidConfig,
    SimError,
)
from sim_server.mavlink_vehicle import VehicleBusy, VehicleTable
from sim_server.metrics import SimMetrics
from sim_server.registry import EnvRegistry
from sim_server.view import LiveView
from sim_server.wire import decode_body, encoded_answer, media_type, sim_error_answer

STEP_ONE_RULE = "/v1/envs/<env_id>/step"
STEP_BATCH_RULE = "/v1/step"
_ENVS_PREFIX, _STEP_SUFFIX = "/v1/envs/", "/step"

WsgiApp = Callable[[dict[str, Any], Callable[..., Any]], Iterable[bytes]]


class Steps:
    """What a step request does, whichever layer parsed it."""

    def __init__(
        self,
        registry: EnvRegistry,
        vehicles: VehicleTable,
        view: LiveView,
        metrics: SimMetrics,
        max_batch: int,
    ) -> None:
        self.registry = registry
        self.vehicles = vehicles
        self.view = view
        self.metrics = metrics
        self.max_batch = max_batch

    def refuse_if_flown(self, env_id: str) -> None:
        if self.vehicles.drives(env_id):
            raise VehicleBusy(
                f"env {env_id!r} is flown by its MAVLink vehicle: steer it over MAVLink, "
                "or DELETE /v1/envs/{id}/mavlink first"
            )

    def one(self, env_id: str, body: StepRequest) -> StepResult:
        self.refuse_if_flown(env_id)
        with self.registry.use(env_id) as env:
            result = env.step_wire(body.action)
            self.view.record(env_id, env.config, result)
        self.metrics.steps.inc()
        return result

    def batch(self, body: BatchStepRequest) -> BatchStepResponse:
        if len(body.items) > self.max_batch:
            raise InvalidConfig(
                f"items: {len(body.items)} items, this server takes at most {self.max_batch}"
            )
        ids = [item.env_id for item in body.items]
        seen: set[str] = set()
        for env_id in ids:
            if env_id in seen:
                raise InvalidConfig(f"items: env {env_id!r} appears more than once")
            seen.add(env_id)
            self.refuse_if_flown(env_id)
        with self.registry.use_many(ids) as envs:
            # Check every env first so a bad item steps none of them.
            for env_id, env in zip(ids, envs, strict=True):
                if env.needs_reset:
                    raise EpisodeOver(f"env {env_id!r}: the episode is over, reset it first")
            try:
                results = [
                    env.batch_step_wire(item.env_id, item.action)
                    for item, env in zip(body.items, envs, strict=True)
                ]
            except DetectorUnavailable:
                # The envs stepped before the failure moved on unseen by the client:
                # end them all, so every env of the batch says "reset me" alike.
                for env in envs:
                    env.end_episode()
                raise
            for result, env in zip(results, envs, strict=True):
                self.view.record(result.env_id, env.config, result)
        self.metrics.steps.inc(len(results))
        return BatchStepResponse.model_construct(results=results)


def step_route(environ: dict[str, Any]) -> tuple[str, str | None] | None:
    """``(rule, env_id)`` when the request is a step this layer answers, else ``None``."""
    if environ.get("REQUEST_METHOD") != "POST":
        return None
    path: str = environ.get("PATH_INFO", "")
    if path == STEP_BATCH_RULE:
        return STEP_BATCH_RULE, None
    if path.startswith(_ENVS_PREFIX) and path.endswith(_STEP_SUFFIX):
        raw = path[len(_ENVS_PREFIX) : -len(_STEP_SUFFIX)]
        if raw and "/" not in raw:
            # WSGI carries the path as latin-1 text; werkzeug's router decodes UTF-8.
            return STEP_ONE_RULE, raw.encode("latin-1").decode("utf-8", "replace")
    return None


def declared_length(environ: dict[str, Any], limit: int) -> int | None:
    """The body's ``Content-Length`` when it is a number within ``limit``, else ``None``."""
    text = environ.get("CONTENT_LENGTH") or ""
    if not text.isdigit():
        return None
    length = int(text)
    return length if length <= limit else None


class StepRoutes:
    """WSGI middleware: answers step requests itself and hands all else to ``inner``."""

    def __init__(
        self,
        inner: WsgiApp,
        steps: Steps,
        max_body_bytes: int,
        token: str | None,
        observe: Callable[[str, int, float], None],
        access_log: logging.Logger | None,
        log: logging.Logger,
    ) -> None:
        self.inner = inner
        self.steps = steps
        self.max_body_bytes = max_body_bytes
        self.token = token or None
        self.observe = observe
        self.access_log = access_log
        self.log = log

    def __call__(self, environ: dict[str, Any], start_response: Callable[..., Any]) -> Any:
        route = step_route(environ)
        if route is None:
            return self.inner(environ, start_response)
        length = declared_length(environ, self.max_body_bytes)
        if length is None:
            return self.inner(environ, start_response)
        started = time.perf_counter()
        rule, env_id = route
        request_id = accept_request_id(environ.get("HTTP_X_REQUEST_ID"))
        context = current_request_id.set(request_id)
        try:
            status, headers, body = self._answer(environ, rule, env_id, length)
            seconds = time.perf_counter() - started
            self.observe(rule, status, seconds)
            if self.access_log is not None:  # inside the context: the line carries the id
                query = environ.get("QUERY_STRING")
                path = environ.get("PATH_INFO", "") + (f"?{query}" if query else "")
                log_access(
                    self.access_log,
                    environ.get("REMOTE_ADDR"),
                    "POST",
                    path,
                    status,
                    len(body),
                    seconds,
                )
        finally:
            current_request_id.reset(context)
        headers.append(("Content-Length", str(len(body))))
        headers.append((REQUEST_ID, request_id))
        start_response(f"{status} {HTTP_STATUS_CODES.get(status, 'unknown').upper()}", headers)
        return [body]

    def _answer(
        self, environ: dict[str, Any], rule: str, env_id: str | None, length: int
    ) -> tuple[int, list[tuple[str, str]], bytes]:
        """Status, headers and body of one step request; every failure as ``ErrorBody``."""
        try:
            if self.token is not None:
                refused = refusal(environ.get("HTTP_AUTHORIZATION"), self.token)
                if refused is not None:  # before the body is read, like every other route
                    return _parts(refused)
            data = environ["wsgi.input"].read(length) if length else b""
            if len(data) != length:
                raise ClientDisconnected("the body ended before its Content-Length")
            media = media_type(environ.get("CONTENT_TYPE"))
            result: BaseModel
            if env_id is None:
                result = self.steps.batch(decode_body(BatchStepRequest, data, media))
            else:
                result = self.steps.one(env_id, decode_body(StepRequest, data, media))
            media, answer = encoded_answer(result, environ.get("HTTP_ACCEPT"))
            return 200, [("Content-Type", media)], answer
        except SimError as exc:
            return _parts(sim_error_answer(exc))
        except ValidationError as exc:
            return _parts(invalid_answer(exc))
        except HTTPException as exc:
            return _parts(http_answer(exc))
        except Exception as exc:  # a service never crashes on a request: a 500 that says why
            path = environ.get("PATH_INFO", rule)
            return _parts(unexpected_answer(exc, self.log, "POST", path))


def _parts(response: Response) -> tuple[int, list[tuple[str, str]], bytes]:
    headers = [(k, v) for k, v in response.headers.items() if k.lower() != "content-length"]
    return response.status_code, headers, response.get_data()
