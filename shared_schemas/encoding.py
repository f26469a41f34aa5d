"""Body encodings of the sim's hot routes: JSON (the default) or MessagePack.

A client sends ``Content-Type: application/msgpack`` to post a MessagePack body and
``Accept: application/msgpack`` to get one back (reset, step, batch step); both
sides go through the same pydantic models as JSON does, so the two encodings cannot
disagree about the format. Errors always come back as a JSON ``ErrorBody``.

Why both: MessagePack bodies are about 40 % smaller (a step result 1.3 kB against
2.1 kB), which matters on a real network; on loopback pydantic's Rust JSON is the
faster of the two (``bench/sim_throughput.py`` measures both side by side).
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
from pydantic import BaseModel

JSON = "application/json"
MSGPACK = "application/msgpack"
MSGPACK_TYPES = (MSGPACK, "application/x-msgpack")
"""The registered name first; the older ``x-`` name is accepted too."""
MAX_DEPTH = 64
"""Nesting deeper than any wire model (a batch of steps is 6 levels)."""

M = TypeVar("M", bound=BaseModel)


class UndecodableBody(ValueError):
    """Bytes declared as MessagePack that are not one complete MessagePack value."""


def wants_msgpack(accept: str | None) -> bool:
    """Whether an ``Accept`` header asks for MessagePack (a substring test: no q-values
    are weighed, the two encodings are equally good answers)."""
    return accept is not None and any(t in accept for t in MSGPACK_TYPES)


def unpack(data: bytes) -> Any:
    """One MessagePack value, or ``UndecodableBody`` saying why not."""
    try:
        value = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise UndecodableBody(f"the body is not valid MessagePack ({exc})") from exc
    _check_depth(value)
    return value


def _check_depth(value: Any) -> None:
    """Refuse nesting the models could never use, before pydantic walks it recursively."""
    level, depth = [value], 0
    while level:
        depth += 1
        if depth > MAX_DEPTH:
            raise UndecodableBody(f"the body nests deeper than {MAX_DEPTH} levels")
        nested: list[Any] = []
        for item in level:
            if isinstance(item, dict):
                nested.extend(item.values())
            elif isinstance(item, list):
                nested.extend(item)
        level = nested


def validate(model: type[M], data: bytes, media_type: str) -> M:
    """``data`` as ``model``, read as MessagePack or JSON by its media type."""
    if media_type in MSGPACK_TYPES:
        return model.model_validate(unpack(data))
    return model.model_validate_json(data)


def pack(model: BaseModel, exclude_none: bool = False) -> bytes:
    data: bytes = msgpack.packb(model.model_dump(mode="json", exclude_none=exclude_none))
    return data
