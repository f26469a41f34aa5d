"""JSON answers and the error mapping shared by every service's Flask app.

Every service answers errors with the same ``ErrorBody``; keeping the mapping of
pydantic, werkzeug and unexpected exceptions in one place means the sim and the
detector cannot drift apart in how a client sees a 4xx. Each app adds only the
handler of its own exception hierarchy.
"""

from __future__ import annotations

import logging

from flask import Flask, Response, request
from pydantic import BaseModel, ValidationError
from werkzeug.exceptions import HTTPException, RequestEntityTooLarge

from shared_schemas.sim import ErrorBody, ErrorDetail

JSON = "application/json"


def json_response(model: BaseModel, status: int = 200) -> Response:
    return Response(model.model_dump_json(), status=status, mimetype=JSON)


def error_response(code: str, message: str, status: int, details: list[ErrorDetail]) -> Response:
    body = ErrorBody(error=code, message=message, status=status, details=details)
    return json_response(body, status)


def validation_details(exc: ValidationError) -> list[ErrorDetail]:
    """pydantic's errors as ``ErrorDetail`` rows (no input echoed back, no URLs)."""
    return [
        ErrorDetail(
            loc=[str(x) if not isinstance(x, int) else x for x in e["loc"]],
            msg=e["msg"],
            type=e["type"],
        )
        for e in exc.errors(include_url=False, include_input=False)
    ]


def read_body(limit: int) -> bytes:
    """The request body, refusing one over ``limit`` bytes with a 413.

    Flask refuses a declared ``Content-Length`` over its ``MAX_CONTENT_LENGTH``
    itself, but silently cuts a chunked body at the limit: refuse that here too.
    """
    data = request.get_data(cache=False)
    if request.content_length is None and len(data) >= limit:
        raise RequestEntityTooLarge(f"the body is over the {limit} byte limit")
    return data


def invalid_answer(exc: ValidationError) -> Response:
    """400 for a body that is not JSON, 422 naming the fields for one that does not fit."""
    details = validation_details(exc)
    if any(d.type == "json_invalid" for d in details):
        return error_response("invalid_json", "the body is not valid JSON", 400, details)
    fields = ", ".join(".".join(str(x) for x in d.loc) or "body" for d in details)
    return error_response("validation_error", f"invalid field(s): {fields}", 422, details)


def http_answer(exc: HTTPException) -> Response:
    """werkzeug's HTTP errors (404, 405, 413, ...) as ``ErrorBody``, keeping their headers."""
    code = (exc.name or "error").lower().replace(" ", "_")
    response = error_response(code, exc.description or code, exc.code or 500, [])
    for name, value in exc.get_headers():
        if name.lower() != "content-type":  # keep e.g. Allow on a 405
            response.headers[name] = value
    return response


def unexpected_answer(exc: Exception, log: logging.Logger, method: str, path: str) -> Response:
    """A 500 that names the exception, logged with its traceback."""
    log.error("unhandled error on %s %s", method, path, exc_info=exc)
    return error_response("internal_error", f"{type(exc).__name__}: {exc}", 500, [])


def install_error_handlers(app: Flask, log: logging.Logger) -> None:
    """Map validation, HTTP and unexpected errors of ``app`` to ``ErrorBody`` answers."""
    app.register_error_handler(ValidationError, invalid_answer)
    app.register_error_handler(HTTPException, http_answer)

    @app.errorhandler(Exception)
    def _unexpected(exc: Exception) -> Response:
        return unexpected_answer(exc, log, request.method, request.path)
