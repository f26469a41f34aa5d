"""The sim's HTTP edge that both of its layers share: bodies in, answers and errors out.

The Flask app and the plain-WSGI step routes (``sim_server.step_routes``) read a
body, refuse a bad one, encode an answer and answer a ``SimError`` through these
functions, so the two cannot drift apart; the env core raises ``SimError``s without
knowing about HTTP.
"""

from __future__ import annotations

from typing import TypeVar

from flask import Response
from pydantic import BaseModel

from shared_schemas import encoding
from shared_schemas.encoding import JSON, MSGPACK, MSGPACK_TYPES
from shared_schemas.responses import error_response
from sim_server.errors import InvalidBody, SimError, UnsupportedMediaType

M = TypeVar("M", bound=BaseModel)
BODY_TYPES = (JSON, *MSGPACK_TYPES)


def media_type(content_type: str | None) -> str:
    """The bare, lower-case media type of a ``Content-Type`` (``""`` when there is none)."""
    return (content_type or "").split(";", 1)[0].strip().lower()


def decode_body(model: type[M], data: bytes, media: str) -> M:
    """``data`` as ``model``; an empty body means ``{}`` (all defaults).

    Raises pydantic's ``ValidationError`` for a body that does not fit (answered 422,
    or 400 for JSON that does not parse), ``InvalidBody`` for undecodable MessagePack
    and ``UnsupportedMediaType`` for any other media type.
    """
    if not data.strip():
        return model.model_validate_json(b"{}")
    if media not in BODY_TYPES:
        raise UnsupportedMediaType(
            f"send the body as {JSON} or {MSGPACK} (got {media or 'no content type'!r})"
        )
    try:
        return encoding.validate(model, data, media)
    except encoding.UndecodableBody as exc:
        raise InvalidBody(str(exc)) from exc


def encoded_answer(model: BaseModel, accept: str | None) -> tuple[str, bytes]:
    """The media type and bytes of an answer: MessagePack when ``Accept`` asks for it."""
    if encoding.wants_msgpack(accept):
        return MSGPACK, encoding.pack(model)
    return JSON, model.model_dump_json().encode()


def sim_error_answer(exc: SimError) -> Response:
    """The ``ErrorBody`` answer of any ``SimError``, with its status."""
    return error_response(exc.code, str(exc), exc.status, [])
