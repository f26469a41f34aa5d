"""MessagePack bodies on the sim's hot routes, against a real loopback server.

A ``SimClient(encoding="msgpack")`` and a JSON one, each on its own env with the same
seed, must see the same episode (reset, steps, a batch): the encoding changes the
bytes, never the answer. Bad MessagePack is a 4xx ``ErrorBody`` in JSON like every
other error, and the answer is MessagePack only when asked for.
"""

from __future__ import annotations

import http.client
from collections.abc import Iterator
from typing import Any

import msgpack
import pytest

from shared_schemas.config import EnvConfig
from shared_schemas.encoding import MSGPACK
from shared_schemas.sim import EnvCreated, ErrorBody, StepResult
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

CONFIG = EnvConfig(scenario="zigzag", seed=11, lost_limit=100_000)
ACTIONS = [[0.3, -0.1, 0.05, 0.2], [1.0, 0.0, -1.0, 0.0], [0.0, 0.5, 0.0, -0.5]]


@pytest.fixture(scope="module")
def sim() -> Iterator[str]:
    with LocalSimServer() as url:
        yield url


def post(url: str, path: str, body: bytes, headers: dict[str, str]) -> tuple[int, str, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", int(url.rsplit(":", 1)[1]), timeout=10)
    try:
        conn.request("POST", path, body, headers)
        reply = conn.getresponse()
        return reply.status, reply.getheader("Content-Type", ""), reply.read()
    finally:
        conn.close()


def test_msgpack_and_json_clients_see_the_same_episode(sim: str) -> None:
    with SimClient(sim) as js, SimClient(sim, encoding="msgpack") as mp:
        a, b = js.create_env(CONFIG).env_id, mp.create_env(CONFIG).env_id
        c, d = js.create_env(CONFIG).env_id, mp.create_env(CONFIG).env_id
        try:
            reset_a, reset_b = js.reset(a, seed=3), mp.reset(b, seed=3)
            assert reset_a.model_dump() == reset_b.model_dump()
            for action in ACTIONS:
                assert js.step(a, action).model_dump() == mp.step(b, action).model_dump()
            js.reset(c, seed=4)
            mp.reset(d, seed=4)
            batch_js = js.step_batch({a: ACTIONS[0], c: ACTIONS[1]}).results
            batch_mp = mp.step_batch({b: ACTIONS[0], d: ACTIONS[1]}).results
            for x, y in zip(batch_js, batch_mp, strict=True):
                assert x.model_dump(exclude={"env_id"}) == y.model_dump(exclude={"env_id"})
        finally:
            for env_id in (a, b, c, d):
                js.delete_env(env_id)


def test_the_answer_is_msgpack_only_when_asked(sim: str) -> None:
    with SimClient(sim) as client:
        env_id = client.create_env(CONFIG).env_id
        client.reset(env_id)
        body = msgpack.packb({"action": ACTIONS[0]})
        path = f"/v1/envs/{env_id}/step"
        status, media, data = post(sim, path, body, {"Content-Type": MSGPACK, "Accept": MSGPACK})
        assert (status, media) == (200, MSGPACK)
        assert StepResult.model_validate(msgpack.unpackb(data)).info.step == 1
        status, media, data = post(sim, path, body, {"Content-Type": MSGPACK})
        assert (status, media) == (200, "application/json")
        assert StepResult.model_validate_json(data).info.step == 2
        client.delete_env(env_id)


BAD: list[tuple[str, bytes, int, str, str | None]] = [
    # (case, body, status, error code, field named)
    ("truncated", msgpack.packb({"action": [0.1, 0.0, 0.0, 0.0]})[:-3], 400, "invalid_body", None),
    ("not msgpack", b"\xc1\xc1\xc1", 400, "invalid_body", None),
    ("two values", msgpack.packb({}) + msgpack.packb({}), 400, "invalid_body", None),
    ("integer map key", msgpack.packb({1: 2}), 400, "invalid_body", None),
    ("deep nesting", b"\x91" * 5000 + b"\xc0", 400, "invalid_body", None),
    (
        "nan action",
        msgpack.packb({"action": [float("nan"), 0, 0, 0]}),
        422,
        "validation_error",
        "action",
    ),
    (
        "inf action",
        msgpack.packb({"action": [0, float("inf"), 0, 0]}),
        422,
        "validation_error",
        "action",
    ),
    ("three numbers", msgpack.packb({"action": [0, 0, 0]}), 422, "validation_error", "action"),
    (
        "bool in action",
        msgpack.packb({"action": [True, 0, 0, 0]}),
        422,
        "validation_error",
        "action",
    ),
    ("bytes action", msgpack.packb({"action": b"\x00" * 4}), 422, "validation_error", "action"),
    (
        "unknown field",
        msgpack.packb({"action": [0, 0, 0, 0], "x": 1}),
        422,
        "validation_error",
        "x",
    ),
    ("a list body", msgpack.packb([0, 0, 0, 0]), 422, "validation_error", None),
]


@pytest.mark.parametrize(
    ("body", "status", "code", "field"), [c[1:] for c in BAD], ids=[c[0] for c in BAD]
)
def test_bad_msgpack_is_a_json_4xx_and_steps_nothing(
    sim: str, body: bytes, status: int, code: str, field: str | None
) -> None:
    with SimClient(sim) as client:
        env_id = client.create_env(CONFIG).env_id
        client.reset(env_id)
        headers = {"Content-Type": MSGPACK, "Accept": MSGPACK}
        got, media, data = post(sim, f"/v1/envs/{env_id}/step", body, headers)
        assert (got, media) == (status, "application/json"), data[:300]
        error = ErrorBody.model_validate_json(data)
        assert error.error == code, error
        if field is not None:
            assert any(d.loc[:1] == [field] for d in error.details), error
        assert client.step(env_id, ACTIONS[0]).info.step == 1  # nothing was stepped
        client.delete_env(env_id)


def test_a_msgpack_config_creates_the_env_json_would(sim: str) -> None:
    body: dict[str, Any] = {"scenario": "circular", "seed": 2, "camera": {"width": 160}}
    status, media, data = post(sim, "/v1/envs", msgpack.packb(body), {"Content-Type": MSGPACK})
    assert (status, media) == (201, "application/json"), data[:300]  # creation answers JSON
    created = EnvCreated.model_validate_json(data)
    assert created.config == EnvConfig.model_validate(body)
    with SimClient(sim) as client:
        client.delete_env(created.env_id)
