"""Request ids: one per request, echoed in ``X-Request-ID``, in every log line it causes;
and the one clock per request that a service's metrics and access log read.

A caller may send its own id (a tame one is kept, anything else is replaced), so a
trainer's or a proxy's id follows the request into the service's logs. The id of
the request being served also sits in a context variable that outgoing calls read:
the sim's calls to the detector carry the id of the step that made them, so one
grep finds a slow step in both services' logs.
"""

from __future__ import annotations

import contextvars
import logging
import re
import sys
import time
import uuid
from collections.abc import Callable

from flask import Flask, Response, g, request

REQUEST_ID = "X-Request-ID"
REQUEST_ID_PATTERN = re.compile(r"[A-Za-z0-9._:-]{1,128}")
"""A caller's id is echoed only if it is this tame; otherwise the service makes one."""
NO_REQUEST = "-"
LOG_FORMAT = "%(asctime)s [%(process)d] %(levelname)s %(name)s rid=%(request_id)s: %(message)s"

current_request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "chaser_request_id", default=None
)


def new_request_id() -> str:
    return uuid.uuid4().hex


def request_id_header() -> dict[str, str]:
    """The header an outgoing call adds to carry the current request's id (if any)."""
    rid = current_request_id.get()
    return {REQUEST_ID: rid} if rid else {}


def accept_request_id(given: str | None) -> str:
    """The caller's id if it is tame, else a new one."""
    return given if given and REQUEST_ID_PATTERN.fullmatch(given) else new_request_id()


def log_access(
    access_log: logging.Logger,
    client: str | None,
    method: str,
    path: str,
    status: int,
    size: int | None,
    seconds: float,
) -> None:
    """One access-log line: client, request line (path with its query), status, bytes, time."""
    access_log.info(
        '%s "%s %s" %s %s %.2fms',
        client or "-",
        method,
        path,
        status,
        "-" if size is None else size,
        1000.0 * seconds,
    )


def install_request_context(
    app: Flask,
    observe: Callable[[str, int, float], None],
    access_log: logging.Logger | None = None,
) -> None:
    """Give every request of ``app`` an id and one clock, and report each answer.

    The id is echoed in ``X-Request-ID`` and set in ``current_request_id`` for the
    request's log lines and outgoing calls. ``observe(route rule, status, seconds)``
    gets every answer (the service's metrics). With ``access_log``, each answer is
    also one line there: client, request line, status, bytes, time. That line is
    written by the app rather than the HTTP server, so it carries the id the app
    assigned (the ``rid=`` of every line, as the log format puts it) and looks the
    same whichever server runs the app.

    One hook of each kind, registered before any other so the clock starts first,
    and reading the WSGI environ directly: a training step is one small request,
    and every hook and request-proxy lookup is paid on each of them.
    """

    @app.before_request
    def _begin() -> None:
        g.started = time.perf_counter()
        g.request_id = accept_request_id(request.environ.get("HTTP_X_REQUEST_ID"))
        g.request_id_token = current_request_id.set(g.request_id)

    @app.after_request
    def _finish(response: Response) -> Response:
        seconds = time.perf_counter() - g.get("started", 0.0)
        response.headers[REQUEST_ID] = g.get("request_id", "")
        rule = request.url_rule
        observe(rule.rule if rule is not None else "unmatched", response.status_code, seconds)
        if access_log is not None:
            log_access(
                access_log,
                request.remote_addr,
                request.method,
                request.full_path.rstrip("?"),
                response.status_code,
                response.calculate_content_length(),
                seconds,
            )
        return response

    @app.teardown_request
    def _forget(exc: BaseException | None) -> None:
        token = g.pop("request_id_token", None)
        if token is not None:
            current_request_id.reset(token)


class RequestIdFilter(logging.Filter):
    """Adds ``request_id`` to every record (``-`` outside a request)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = current_request_id.get() or NO_REQUEST
        return True


def configure_logging(logger_name: str = "chaser", level: int = logging.INFO) -> None:
    """Send the project's log records to stderr with their request id (once per process)."""
    logger = logging.getLogger(logger_name)
    if any(isinstance(f, RequestIdFilter) for h in logger.handlers for f in h.filters):
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(RequestIdFilter())
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
