"""The detector service's exceptions, each carrying the HTTP status it maps to.

Image decoding raises these without knowing about HTTP; the Flask app turns any
of them into an ``ErrorBody`` in one place (``app.py``). Every problem with a
client's image is one of these, so no bad image can surface as a 500.
"""

from __future__ import annotations

from shared_schemas.sim import ErrorDetail


class ServiceError(Exception):
    """Base of every error the detector service reports to a client.

    ``details`` name the query fields at fault, as pydantic's errors would, for the
    problems only the service can see (a raw body that does not match its shape).
    """

    status = 500
    code = "internal_error"

    def __init__(self, message: str, details: list[ErrorDetail] | None = None) -> None:
        super().__init__(message)
        self.details = details or []


def query_field(name: str, message: str, kind: str) -> ErrorDetail:
    """An ``ErrorDetail`` for query parameter ``name``, located as pydantic locates query fields."""
    return ErrorDetail(loc=[name], msg=message, type=kind)


class EmptyBody(ServiceError):
    status = 400
    code = "empty_body"


class BadImage(ServiceError):
    """Bytes that are not (or no longer, when truncated) an image of the declared type."""

    status = 400
    code = "bad_image"


class BadShape(ServiceError):
    """A raw RGB body whose length does not match the width, height (and count) given."""

    status = 422
    code = "bad_shape"


class ImageTooLarge(ServiceError):
    """More pixels than the server's limit: refused before anything is decoded."""

    status = 413
    code = "image_too_large"


class UnsupportedMediaType(ServiceError):
    status = 415
    code = "unsupported_media_type"


class BatchTooLarge(ServiceError):
    """A batch over the server's ``max_batch``: a valid count this server will not take."""

    status = 422
    code = "batch_too_large"

    def __init__(self, count: int, max_batch: int) -> None:
        message = f"count: {count} frames, this server takes at most {max_batch} per batch"
        super().__init__(message, [query_field("count", message, "less_than_equal")])
