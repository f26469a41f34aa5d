"""Hypothesis properties of the wire models: valid ones round-trip, invalid ones are 4xx.

Bodies are drawn from the OpenAPI documents the services serve (schemathesis turns
each request schema into a strategy), so the properties also check that the
documents say what the models accept: a body valid under its schema validates,
except where a cross-field rule (a pydantic model validator, which JSON Schema
cannot state) refuses it, and then only with that rule's ``value_error``.

Over a real loopback sim server, two properties with an oracle written
independently of the models: any JSON in a step's ``action`` is stepped exactly
when it is four finite numbers in [-1, 1] (and is a 422 naming ``action``
otherwise); a batch with any bad item is refused whole and steps no env.
"""

from __future__ import annotations

import http.client
import json
import math
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError
from schemathesis.core import NotSet

from shared_schemas.config import EnvConfig
from shared_schemas.detector import BatchDetectQuery, DetectQuery
from shared_schemas.openapi import DETECTOR_ROUTES, SIM_ROUTES, build_openapi
from shared_schemas.sim import (
    BatchStepRequest,
    ErrorBody,
    ResetRequest,
    StepRequest,
    StepResult,
    VehicleAttach,
)
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

SETTINGS = settings(
    max_examples=40, deadline=None, database=None, suppress_health_check=list(HealthCheck)
)
SIM_SCHEMA = schemathesis.openapi.from_dict(build_openapi("sim", "0", SIM_ROUTES))
DETECTOR_SCHEMA = schemathesis.openapi.from_dict(build_openapi("detector", "0", DETECTOR_ROUTES))
BODIES: list[tuple[str, str, type[BaseModel]]] = [
    ("POST", "/v1/envs", EnvConfig),
    ("POST", "/v1/envs/{env_id}/reset", ResetRequest),
    ("POST", "/v1/envs/{env_id}/step", StepRequest),
    ("POST", "/v1/step", BatchStepRequest),
    ("POST", "/v1/envs/{env_id}/mavlink", VehicleAttach),
]
QUERIES: list[tuple[str, str, type[BaseModel]]] = [
    ("POST", "/v1/detect", DetectQuery),
    ("POST", "/v1/detect/batch", BatchDetectQuery),
]
CROSS_FIELD = {"value_error"}
"""What a model validator raises; every other error type is a schema the document misstates."""


def body_of(case: schemathesis.Case) -> Any:
    """The case's JSON body; none at all is ``{}``, as the sim server reads an empty body."""
    return {} if isinstance(case.body, NotSet) else case.body


def round_trips(model: BaseModel) -> None:
    cls = type(model)
    assert cls.model_validate_json(model.model_dump_json()) == model
    assert cls.model_validate(model.model_dump()) == model


@pytest.mark.parametrize(("method", "path", "model"), BODIES, ids=[m.__name__ for *_, m in BODIES])
def test_bodies_valid_under_the_document_validate_and_round_trip(
    method: str, path: str, model: type[BaseModel]
) -> None:
    bodies = SIM_SCHEMA[path][method].as_strategy().map(body_of)

    @SETTINGS
    @given(bodies)
    def check(body: Any) -> None:
        try:
            parsed = model.model_validate_json(json.dumps(body))
        except ValidationError as exc:
            kinds = {e["type"] for e in exc.errors()}
            assert kinds <= CROSS_FIELD, (body, exc.errors())
            return
        round_trips(parsed)

    check()


@pytest.mark.parametrize(
    ("method", "path", "model"), QUERIES, ids=[m.__name__ for *_, m in QUERIES]
)
def test_detector_queries_valid_under_the_document_validate_and_round_trip(
    method: str, path: str, model: type[BaseModel]
) -> None:
    queries = DETECTOR_SCHEMA[path][method].as_strategy().map(lambda case: case.query or {})

    @SETTINGS
    @given(queries)
    def check(query: dict[str, Any]) -> None:
        # On the wire every query value is a string, as Flask hands them to the model.
        as_sent = {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in query.items()}
        round_trips(model.model_validate(as_sent))

    check()


@pytest.mark.parametrize(("method", "path", "model"), BODIES, ids=[m.__name__ for *_, m in BODIES])
def test_bodies_invalid_under_the_document_fail_only_as_validation_errors(
    method: str, path: str, model: type[BaseModel]
) -> None:
    """Whatever breaks the schema parses to a model or a ``ValidationError`` (the app's
    400/422), never another exception (the app's 500)."""
    strategy = SIM_SCHEMA[path][method].as_strategy(
        generation_mode=schemathesis.GenerationMode.NEGATIVE
    )
    bodies = strategy.map(body_of)

    @SETTINGS
    @given(bodies)
    def check(body: Any) -> None:
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        try:
            parsed = model.model_validate_json(data)
        except ValidationError:
            return
        round_trips(parsed)

    check()


# ---- over a real server ---------------------------------------------------------------------

JSON_LEAF = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(10**30), max_value=10**30)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.floats(min_value=-1.0, max_value=1.0)
    | st.text(max_size=8)
)
ANY_JSON = st.recursive(
    JSON_LEAF, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(), inner)
)
ACTIONS = st.lists(JSON_LEAF, min_size=0, max_size=6) | ANY_JSON
LONG_EPISODE = EnvConfig(scenario="straight", seed=3, lost_limit=100_000, max_steps=1_000_000)


def valid_action(action: Any) -> bool:
    """The spec of an action, independent of the models: four finite numbers in [-1, 1]."""
    return (
        isinstance(action, list)
        and len(action) == 4
        and all(
            isinstance(x, int | float)
            and not isinstance(x, bool)
            and math.isfinite(x)
            and -1.0 <= x <= 1.0
            for x in action
        )
    )


class Wire:
    """One kept-alive connection sending exactly the bytes a test wrote."""

    def __init__(self, url: str) -> None:
        self.conn = http.client.HTTPConnection("127.0.0.1", int(url.rsplit(":", 1)[1]), timeout=10)

    def close(self) -> None:
        self.conn.close()

    def post(self, path: str, body: bytes) -> tuple[int, bytes]:
        self.conn.request("POST", path, body, {"Content-Type": "application/json"})
        reply = self.conn.getresponse()
        return reply.status, reply.read()


@pytest.fixture(scope="module")
def sim() -> Iterator[str]:
    with LocalSimServer() as url:
        yield url


@pytest.fixture(scope="module")
def two_envs(sim: str) -> Iterator[tuple[SimClient, str, str]]:
    with SimClient(sim) as client:
        a = client.create_env(LONG_EPISODE).env_id
        b = client.create_env(LONG_EPISODE).env_id
        client.reset(a)
        client.reset(b)
        yield client, a, b


def steps_of(client: SimClient, env_id: str) -> int:
    return next(e.step for e in client.list_envs().envs if e.env_id == env_id)


def test_any_action_is_stepped_exactly_when_it_is_valid(
    sim: str, two_envs: tuple[SimClient, str, str]
) -> None:
    client, env_id, _ = two_envs
    wire = Wire(sim)

    @settings(max_examples=150, deadline=None, database=None)
    @given(ACTIONS)
    def check(action: Any) -> None:
        before = steps_of(client, env_id)
        status, data = wire.post(f"/v1/envs/{env_id}/step", json.dumps({"action": action}).encode())
        if valid_action(action):
            assert status == 200, (action, data[:300])
            result = StepResult.model_validate_json(data)
            assert result.info.step == before + 1
            round_trips(result)
        else:
            assert status == 422, (action, status, data[:300])
            error = ErrorBody.model_validate_json(data)
            assert all(d.loc[:1] == ["action"] for d in error.details), error
            assert steps_of(client, env_id) == before

    try:
        check()
    finally:
        wire.close()


def test_a_batch_with_any_bad_item_steps_no_env(
    sim: str, two_envs: tuple[SimClient, str, str]
) -> None:
    client, a, b = two_envs
    wire = Wire(sim)

    @settings(max_examples=60, deadline=None, database=None)
    @given(ACTIONS, ACTIONS)
    def check(first: Any, second: Any) -> None:
        before = (steps_of(client, a), steps_of(client, b))
        items = [{"env_id": a, "action": first}, {"env_id": b, "action": second}]
        status, data = wire.post("/v1/step", json.dumps({"items": items}).encode())
        after = (steps_of(client, a), steps_of(client, b))
        if valid_action(first) and valid_action(second):
            assert status == 200, data[:300]
            assert after == (before[0] + 1, before[1] + 1)
        else:
            assert status == 422, (status, data[:300])
            assert after == before  # the good item was not stepped either

    try:
        check()
    finally:
        wire.close()
