"""Schema-driven fuzzing of a running service from its own ``/openapi.json``.

schemathesis turns each operation of the document into a Hypothesis strategy of
requests, valid ones (``positive``) and ones that break the schema (``negative``);
``fuzz`` sends them to a real server over loopback until the request budget is
spent and records every answer. Nothing is raised mid-run: a 5xx is recorded with
the request that caused it, so one bad endpoint does not hide another, and the
test asserts on the whole record at the end.

Why the loop is ours and not schemathesis's pytest plugin: the budget is a total
per service (the issue's "at least 1 000 requests"), operations without inputs run
out of distinct requests after one, and path parameters need a real env id some of
the time to get past the 404. ``Target`` says how to do that for one service.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import Case, GenerationMode, Response
from schemathesis.core.result import Err

from shared_schemas.encoding import MSGPACK_TYPES
from shared_schemas.sim import ErrorBody

FUZZ_REQUESTS_ENV = "CHASER_FUZZ_REQUESTS"
"""Requests per service: the default run's small count; ``make fuzz`` sets 1000."""
FUZZ_SEED_ENV = "CHASER_FUZZ_SEED"
DEFAULT_REQUESTS = 100
MAX_SECONDS = 300.0
"""A hard stop per service, whatever the budget: the run always ends by itself."""
REQUEST_TIMEOUT_S = 30.0
MODES = (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)
FRONT_DOOR_STATUSES = (414, 431)
"""The HTTP server's own answers to a request line or headers over its limits (granian:
about 400 KB of head), sent before the app runs, so without an ``ErrorBody``."""


@schemathesis.serializer(*MSGPACK_TYPES)
def _msgpack(context: Any, value: Any) -> bytes:
    """The sim's MessagePack bodies, so the fuzzer sends those too (negative data
    schemathesis generates is plain JSON-like values, which MessagePack can hold)."""
    return bytes(msgpack.packb(_fit(value)))


def _fit(value: Any) -> Any:
    """Integers past MessagePack's 64 bits as floats (it has no bigger integer)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return value if -(2**63) <= value < 2**64 else float(value)
    if isinstance(value, list):
        return [_fit(v) for v in value]
    if isinstance(value, dict):
        return {k: _fit(v) for k, v in value.items()}
    return value


def budget() -> int:
    return int(os.environ.get(FUZZ_REQUESTS_ENV, DEFAULT_REQUESTS))


def fuzz_seed() -> int:
    return int(os.environ.get(FUZZ_SEED_ENV, "0"))


@dataclass(frozen=True)
class Sent:
    """One request and its answer, kept short enough to print."""

    method: str
    path: str
    mode: str
    query: dict[str, Any] | None
    media_type: str | None
    body: str
    status: int
    answer: str

    def __str__(self) -> str:
        return (
            f"{self.status} {self.answer} <- {self.method} {self.path} ({self.mode}) "
            f"type={self.media_type} query={_short(self.query)} body={self.body}"
        )


@dataclass
class Record:
    """What a fuzzing run sent and got back."""

    statuses: Counter[tuple[str, str, int]] = field(default_factory=Counter)
    server_errors: list[Sent] = field(default_factory=list)
    bad_error_bodies: list[Sent] = field(default_factory=list)
    requests: int = 0
    seconds: float = 0.0

    def table(self) -> str:
        rows = sorted(self.statuses.items())
        return "\n".join(f"{m:6} {p:32} {s} x{n}" for (m, p, s), n in rows)


@dataclass
class Target:
    """One service under fuzzing.

    ``path_parameters`` gives real values for an operation (an env that exists) or
    ``None`` to let schemathesis invent them; ``after`` runs after each answer so a
    created env or vehicle can be removed again (the env cap is not what is tested).
    """

    url: str
    path_parameters: Callable[[str, str], dict[str, str] | None] = lambda method, path: None
    after: Callable[[Case, Response, requests.Session], None] = lambda case, response, session: None


def _short(value: Any, limit: int = 160) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _check(case: Case, mode: str, response: Response, record: Record) -> None:
    status = response.status_code
    record.requests += 1
    record.statuses[(case.method.upper(), case.operation.path, status)] += 1
    sent = Sent(
        case.method.upper(),
        case.formatted_path,
        mode,
        case.query,
        case.media_type,
        _short(case.body),
        status,
        _short(response.content[:400]),
    )
    if status >= 500:
        record.server_errors.append(sent)
    elif status >= 400 and status not in FRONT_DOOR_STATUSES:
        try:
            ErrorBody.model_validate_json(response.content)
        except ValueError:
            record.bad_error_bodies.append(sent)


def fuzz(target: Target, requests_wanted: int, seed_value: int = 0) -> Record:
    """Send at least ``requests_wanted`` generated requests (or stop at ``MAX_SECONDS``).

    Each round gives every operation × mode (× real / invented path values) an equal
    share of what is left; operations that cannot make new requests (no inputs) drop
    out after their first, so the others get the rest.
    """
    schema = schemathesis.openapi.from_url(f"{target.url}/openapi.json")
    strategies: list[tuple[str, Any]] = []  # (mode, strategy of Case)
    for result in schema.get_all_operations():
        if isinstance(result, Err):
            raise result.err()  # the document itself is broken: that is the finding
        op = result.ok()
        fixed = target.path_parameters(op.method.upper(), op.path)
        for mode in MODES:
            strategies.append((mode.value, op.as_strategy(generation_mode=mode)))
            if fixed is not None:
                strategies.append(
                    (mode.value, op.as_strategy(generation_mode=mode, path_parameters=fixed))
                )
    record = Record()
    started = time.monotonic()
    exhausted: set[int] = set()
    with requests.Session() as session:
        for round_no in range(50):  # bounded: every round sends at least one request or stops
            live = [i for i in range(len(strategies)) if i not in exhausted]
            left = requests_wanted - record.requests
            if left <= 0 or not live or time.monotonic() - started > MAX_SECONDS:
                break
            share = max(1, -(-left // len(live)))
            for i in live:
                mode_name, strategy = strategies[i]
                before = record.requests
                _run(
                    target,
                    strategy,
                    mode_name,
                    share,
                    seed_value + 7919 * round_no + i,
                    record,
                    session,
                )
                if record.requests - before < share:
                    exhausted.add(i)  # Hypothesis ran out of distinct inputs
                if time.monotonic() - started > MAX_SECONDS:
                    break
    record.seconds = time.monotonic() - started
    return record


def _run(
    target: Target,
    strategy: Any,
    mode: str,
    examples: int,
    seed_value: int,
    record: Record,
    session: requests.Session,
) -> None:
    @seed(seed_value)
    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def send(case: Case) -> None:
        response = case.call(base_url=target.url, session=session, timeout=REQUEST_TIMEOUT_S)
        _check(case, mode, response, record)
        target.after(case, response, session)

    with contextlib.suppress(Unsatisfiable):  # no negative request without any inputs
        send()
