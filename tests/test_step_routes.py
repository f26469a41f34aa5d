"""The plain-WSGI step routes (``sim_server.step_routes``) answer as Flask's routes would.

Each case goes to a real server on loopback twice: once with a ``Content-Length``
(answered by ``StepRoutes``) and once chunked (handed to Flask's own step routes).
Both must give the same status and error body; successful steps must have the same
shape. Then the route matching, the metrics, the access log and a 500 in process.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
from http_helpers import Reply, metric, metrics_text, raw

from shared_schemas.config import EnvConfig
from shared_schemas.encoding import MSGPACK
from shared_schemas.sim import BatchStepResponse, StepResult
from sim_server.app import create_app
from sim_server.settings import SimServerSettings
from sim_server.step_routes import STEP_BATCH_RULE, STEP_ONE_RULE, StepRoutes, Steps, step_route
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

JSON = "application/json"
STABLE = {"lost_limit": 10_000, "max_steps": 10_000}


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    log = tmp_path_factory.mktemp("steps") / "sim.log"
    with LocalSimServer(["--access-log"], log_path=log) as url:
        yield url, log


@pytest.fixture(scope="module")
def envs(sim: tuple[str, Path]) -> Iterator[tuple[str, str]]:
    """Two reset envs (one per path a request can take), so the cases stay comparable."""
    with SimClient(sim[0]) as client:
        ids = [client.create_env(EnvConfig(**STABLE)).env_id for _ in range(2)]
        for env_id in ids:
            client.reset(env_id, seed=3)
        yield ids[0], ids[1]


def both(url: str, path: str, body: bytes, content_type: str | None) -> list[Reply]:
    """The same request with a Content-Length and chunked."""
    return [
        raw(url, "POST", path, body, content_type),
        raw(url, "POST", path, iter([body]), content_type),
    ]


def test_routes_this_layer_takes() -> None:
    post = {"REQUEST_METHOD": "POST"}
    assert step_route({**post, "PATH_INFO": "/v1/step"}) == (STEP_BATCH_RULE, None)
    assert step_route({**post, "PATH_INFO": "/v1/envs/ab12/step"}) == (STEP_ONE_RULE, "ab12")
    # UTF-8 in the path arrives as latin-1 text (PEP 3333) and is decoded like werkzeug's.
    wsgi_path = "/v1/envs/é/step".encode().decode("latin-1")
    assert step_route({**post, "PATH_INFO": wsgi_path}) == (STEP_ONE_RULE, "é")
    for path in ("/v1/step/", "/v1/envs//step", "/v1/envs/a/b/step", "/v1/envs/a/reset"):
        assert step_route({**post, "PATH_INFO": path}) is None, path
    assert step_route({"REQUEST_METHOD": "GET", "PATH_INFO": "/v1/step"}) is None


def test_a_step_is_the_same_answer_on_both_paths(
    sim: tuple[str, Path], envs: tuple[str, str]
) -> None:
    url, _ = sim
    body = b'{"action": [0.5, 0.0, 0.1, 0.0]}'
    fast = raw(url, "POST", f"/v1/envs/{envs[0]}/step", body, JSON)
    flask = raw(url, "POST", f"/v1/envs/{envs[1]}/step", iter([body]), JSON)
    for reply in (fast, flask):
        assert reply.status == 200, reply.body[:300]
        assert reply.headers["content-type"] == JSON
        assert int(reply.headers["content-length"]) == len(reply.body)
        assert re.fullmatch(r"[0-9a-f]{32}", reply.headers["x-request-id"])
    one, two = StepResult.model_validate_json(fast.body), StepResult.model_validate_json(flask.body)
    # Same seed, same action: the two envs are in the same state after the step.
    assert one.model_dump() == two.model_dump()


def test_batch_and_msgpack_on_the_plain_path(sim: tuple[str, Path], envs: tuple[str, str]) -> None:
    url, _ = sim
    items = [{"env_id": e, "action": [0.0, 0.0, 0.0, 0.0]} for e in envs]
    reply = raw(
        url, "POST", "/v1/step", msgpack.packb({"items": items}), MSGPACK, {"Accept": MSGPACK}
    )
    assert reply.status == 200 and reply.headers["content-type"] == MSGPACK
    batch = BatchStepResponse.model_validate(msgpack.unpackb(reply.body))
    assert [r.env_id for r in batch.results] == list(envs)
    first, second = (r.model_dump(exclude={"env_id"}) for r in batch.results)
    assert first == second


@pytest.mark.parametrize(
    ("case", "path", "body", "content_type", "status", "code"),
    [
        (
            "unknown env",
            "/v1/envs/nope/step",
            b'{"action": [0, 0, 0, 0]}',
            JSON,
            404,
            "env_not_found",
        ),
        ("not JSON", "/v1/envs/{a}/step", b'{"action": [0,', JSON, 400, "invalid_json"),
        ("no action", "/v1/envs/{a}/step", b"{}", JSON, 422, "validation_error"),
        ("short action", "/v1/envs/{a}/step", b'{"action": [0]}', JSON, 422, "validation_error"),
        ("NaN", "/v1/envs/{a}/step", b'{"action": [NaN, 0, 0, 0]}', JSON, 422, "validation_error"),
        (
            "text body",
            "/v1/envs/{a}/step",
            b"action=1",
            "text/plain",
            415,
            "unsupported_media_type",
        ),
        ("bad msgpack", "/v1/envs/{a}/step", b"\xc1", MSGPACK, 400, "invalid_body"),
        (
            "duplicate items",
            "/v1/step",
            b'{"items": [{"env_id": "{a}", "action": [0, 0, 0, 0]},'
            b' {"env_id": "{a}", "action": [0, 0, 0, 0]}]}',
            JSON,
            422,
            "invalid_config",
        ),
        ("empty batch body", "/v1/step", b"", JSON, 422, "validation_error"),
    ],
)
def test_errors_are_the_same_on_both_paths(
    sim: tuple[str, Path],
    envs: tuple[str, str],
    case: str,
    path: str,
    body: bytes,
    content_type: str,
    status: int,
    code: str,
) -> None:
    url, _ = sim
    path = path.replace("{a}", envs[0])
    body = body.replace(b"{a}", envs[0].encode())
    fast, flask = both(url, path, body, content_type)
    for reply in (fast, flask):
        assert reply.status == status, (case, reply.status, reply.body[:300])
        assert reply.headers["content-type"].startswith(JSON)
        assert reply.json()["error"] == code, (case, reply.json())
        assert "x-request-id" in reply.headers
    assert fast.json() == flask.json(), case


def test_an_episode_over_is_409_on_both_paths(sim: tuple[str, Path]) -> None:
    url, _ = sim
    with SimClient(url) as client:
        env_id = client.create_env(EnvConfig(**STABLE)).env_id  # never reset
        fast, flask = both(url, f"/v1/envs/{env_id}/step", b'{"action": [0, 0, 0, 0]}', JSON)
        assert fast.status == flask.status == 409
        assert fast.json() == flask.json()
        client.delete_env(env_id)


def test_steps_are_counted_and_logged_with_their_id(
    sim: tuple[str, Path], envs: tuple[str, str]
) -> None:
    url, log = sim
    before = metrics_text(url)
    pattern = r'chaser_sim_requests_total\{route="/v1/envs/<env_id>/step",status="200"\}'

    def ok_steps(text: str) -> float:
        match = re.search(pattern + r" (\S+)", text)
        return float(match.group(1)) if match else 0.0

    steps = metric(before, "chaser_sim_env_steps_total")
    body = b'{"action": [0, 0, 0, 0]}'
    for _ in range(3):
        reply = raw(
            url, "POST", f"/v1/envs/{envs[0]}/step", body, JSON, {"X-Request-ID": "step-9.z"}
        )
        assert reply.status == 200 and reply.headers["x-request-id"] == "step-9.z"
    after = metrics_text(url)
    assert ok_steps(after) == ok_steps(before) + 3
    assert metric(after, "chaser_sim_env_steps_total") == steps + 3
    assert re.search(
        rf'rid=step-9\.z: .*"POST /v1/envs/{envs[0]}/step" 200 \d+ ', _wait_for_log(log)
    )


def _wait_for_log(log: Path) -> str:
    deadline = time.monotonic() + 5.0
    text = log.read_text()
    while "step-9.z" not in text and time.monotonic() < deadline:
        time.sleep(0.05)
        text = log.read_text()
    return text


def test_an_unexpected_error_is_a_500_that_names_it(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    app = create_app(SimServerSettings())
    client = app.test_client()
    env_id = client.post("/v1/envs", json=STABLE).get_json()["env_id"]
    assert client.post(f"/v1/envs/{env_id}/reset", json={}).status_code == 200

    def broken(self: Steps, env_id: str, body: object) -> None:
        raise RuntimeError("the physics engine fell over")

    monkeypatch.setattr(Steps, "one", broken)
    with caplog.at_level(logging.ERROR, logger="chaser.sim"):
        reply = client.post(f"/v1/envs/{env_id}/step", json={"action": [0, 0, 0, 0]})
    assert reply.status_code == 500
    data = reply.get_json()
    assert data["error"] == "internal_error" and "the physics engine fell over" in data["message"]
    assert reply.headers["X-Request-ID"]
    assert any("unhandled error on POST" in r.getMessage() for r in caplog.records)
    monkeypatch.undo()
    again = client.post(f"/v1/envs/{env_id}/step", json={"action": [0, 0, 0, 0]})
    assert again.status_code == 200, "the next request is served as usual"


@pytest.mark.parametrize("step_routes", ["wsgi", "flask"])
def test_the_step_routes_setting_picks_who_answers(step_routes: str) -> None:
    app = create_app(SimServerSettings.model_validate({"step_routes": step_routes}))
    assert isinstance(app.wsgi_app, StepRoutes) == (step_routes == "wsgi")
    client = app.test_client()
    env_id = client.post("/v1/envs", json=STABLE).get_json()["env_id"]
    client.post(f"/v1/envs/{env_id}/reset", json={"seed": 3})
    reply = client.post(f"/v1/envs/{env_id}/step", json={"action": [0.5, 0, 0, 0]})
    assert reply.status_code == 200
    assert StepResult.model_validate_json(reply.data).info.step == 1
