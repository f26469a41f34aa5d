"""Integration tests of the sim server's HTTP API against real server processes.

Two servers are started once for the module with ``LocalSimServer`` on free loopback
ports: a normal one (default settings) and a "tight" one (2 envs, 1 s TTL, 0.2 s reap
interval, 4 KiB bodies) for the cap, TTL-reaping and 413 tests. Well-formed calls go
through ``SimClient``; malformed ones are sent with raw ``http.client`` on a fresh
connection so the body and headers are exactly what the test wrote.

The last test checks the normal server survived everything before it, so keep it last.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from http_helpers import Reply, metric, metrics_text, raw

from shared_schemas.config import EnvConfig, ScenarioName
from shared_schemas.openapi import SIM_ROUTES, flask_rule
from shared_schemas.sim import EnvCreated, ErrorBody, StepResult
from shared_schemas.version import PACKAGE_VERSION, PROTOCOL_VERSION
from sim_server.settings import SimServerSettings
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient, SimClientError

JSON = "application/json"
TIMEOUT_S = 10.0
TIGHT_ARGS = ["--max-envs", "2", "--env-ttl", "1", "--reap-interval", "0.2", "--max-body", "4096"]
TIGHT_MAX_BODY = 4096

# An episode that cannot end during a test: "straight" keeps the intruder near the
# camera axis, and a huge lost limit means leaving the view never terminates it.
STABLE: dict[str, Any] = {"scenario": "straight", "seed": 7, "lost_limit": 100_000}
ACTION = [0.2, 0.0, 0.0, 0.05]
ZERO = b'{"action":[0,0,0,0]}'
UNKNOWN_ENV = "0123456789abcdef"

# 500s the known-bug (xfail) tests provoke on the normal server on purpose; the last
# test allows exactly these and no others.
EXPECTED_500S: list[str] = []


# ---- plumbing -----------------------------------------------------------------------


def names_field(body: ErrorBody, field: str) -> bool:
    """A detail whose loc names ``field``.

    Cross-field checks (pydantic model validators) can only report ``loc == []``, the
    body as a whole; for those the field must at least be named in the message.
    """
    return any(field in d.loc or (not d.loc and field in d.msg) for d in body.details)


def assert_error(
    reply: Reply, status: int, error: str | None = None, field: str | None = None
) -> ErrorBody:
    """``reply`` is an ErrorBody with this status (and code, and for a 422 the field)."""
    assert reply.status == status, (reply.status, reply.body[:300])
    assert reply.headers.get("content-type", "").startswith(JSON), reply.headers
    data = reply.json()
    assert {"error", "message", "status", "details"} <= data.keys(), data
    body = ErrorBody.model_validate(data)
    assert body.status == status
    assert body.message
    if error is not None:
        assert body.error == error, data
    if field is not None:
        assert status == 422
        assert names_field(body, field), data
    return body


def decode(image: bytes) -> np.ndarray:
    frame = cv2.imdecode(np.frombuffer(image, dtype=np.uint8), cv2.IMREAD_COLOR)
    assert frame is not None, "not a decodable image"
    return frame


def wait_for(condition: Callable[[], bool], timeout_s: float, interval_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while True:
        if condition():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


# ---- fixtures: real servers ---------------------------------------------------------


@contextlib.contextmanager
def running(extra_args: list[str], log: Path) -> Iterator[LocalSimServer]:
    server = LocalSimServer(extra_args, log_path=log)
    try:
        server.start()
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalSimServer]:
    with running([], tmp_path_factory.mktemp("sim") / "normal.log") as s:
        yield s


@pytest.fixture(scope="module")
def tight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalSimServer]:
    with running(TIGHT_ARGS, tmp_path_factory.mktemp("sim") / "tight.log") as s:
        yield s


@pytest.fixture(scope="module")
def client(server: LocalSimServer) -> Iterator[SimClient]:
    with SimClient(server.url, timeout_s=TIMEOUT_S) as c:
        yield c


@pytest.fixture
def make_env(client: SimClient) -> Iterator[Callable[..., EnvCreated]]:
    """Creates envs on the normal server and deletes them after the test."""
    created: list[str] = []

    def make(**config: Any) -> EnvCreated:
        env = client.create_env(EnvConfig(**config))
        created.append(env.env_id)
        return env

    yield make
    for env_id in created:
        with contextlib.suppress(SimClientError):
            client.delete_env(env_id)


@pytest.fixture
def ready_env(client: SimClient, make_env: Callable[..., EnvCreated]) -> str:
    """A STABLE env, reset, on the normal server."""
    env_id = make_env(**STABLE).env_id
    client.reset(env_id)
    return env_id


# ---- 1. service endpoints -----------------------------------------------------------


def test_healthz(server: LocalSimServer) -> None:
    reply = raw(server.url, "GET", "/healthz")
    assert reply.status == 200
    assert reply.headers["content-type"].startswith(JSON)
    assert reply.json() == {"status": "ok"}


def test_info_normal_server(server: LocalSimServer) -> None:
    reply = raw(server.url, "GET", "/v1/info")
    assert reply.status == 200
    info = reply.json()
    assert info["version"] == PACKAGE_VERSION
    assert info["protocol_version"] == PROTOCOL_VERSION
    assert set(info["scenarios"]) == {s.value for s in ScenarioName}
    assert "tiny" in info["renderers"]
    defaults = SimServerSettings()
    assert info["limits"] == {
        "max_envs": defaults.max_envs,
        "env_ttl_s": defaults.env_ttl_s,
        "max_body_bytes": defaults.max_body_bytes,
        "max_batch": defaults.max_batch,
    }


def test_info_tight_server_limits_match_flags(tight: LocalSimServer) -> None:
    reply = raw(tight.url, "GET", "/v1/info")
    assert reply.status == 200
    limits = reply.json()["limits"]
    assert limits["max_envs"] == 2
    assert limits["env_ttl_s"] == 1.0
    assert limits["max_body_bytes"] == TIGHT_MAX_BODY


def test_openapi_document_and_served_routes_match_the_table(
    server: LocalSimServer, client: SimClient, make_env: Callable[..., EnvCreated]
) -> None:
    reply = raw(server.url, "GET", "/openapi.json")
    assert reply.status == 200
    doc = reply.json()
    assert doc["openapi"] == "3.1.0"
    assert set(doc["paths"]) == {r.path for r in SIM_ROUTES}
    documented = {(path, method) for path, ops in doc["paths"].items() for method in ops}
    assert documented == {(r.path, r.method) for r in SIM_ROUTES}

    # Every documented operation is served and answers its documented success status
    # (reset first so step/render can succeed, delete last).
    env_id = make_env(**STABLE).env_id
    bodies = {
        "/v1/envs": b"{}",
        "/v1/envs/{env_id}/reset": b"{}",
        "/v1/envs/{env_id}/step": ZERO,
        "/v1/step": json.dumps({"items": [{"env_id": env_id, "action": [0, 0, 0, 0]}]}).encode(),
    }
    order = sorted(SIM_ROUTES, key=lambda r: (r.method == "delete", not r.path.endswith("reset")))
    for route in order:
        path = route.path.replace("{env_id}", env_id)
        body = bodies.get(route.path) if route.method == "post" else None
        reply = raw(server.url, route.method.upper(), path, body, JSON if body else None)
        assert reply.status not in (404, 405), (route.method, route.path, reply.body[:200])
        assert reply.status == route.status, (route.method, route.path, reply.body[:200])
        if reply.status != 204:
            assert reply.headers["content-type"].startswith(route.content), route.path
        if route.method == "post" and route.path == "/v1/envs":
            client.delete_env(reply.json()["env_id"])
        # Methods the table does not list are refused on every documented path.
        for method in ("PUT", "PATCH"):
            assert_error(raw(server.url, method, path), 405, "method_not_allowed")

    # The Flask rule that answered each operation is the table's path in Flask syntax.
    text = metrics_text(server.url)
    for route in SIM_ROUTES:
        label = (
            f'chaser_sim_requests_total{{route="{flask_rule(route.path)}",status="{route.status}"}}'
        )
        assert label in text, label


def test_metrics_counters(server: LocalSimServer, client: SimClient, ready_env: str) -> None:
    before = metrics_text(server.url)
    assert "chaser_sim_requests_total" in before
    assert "chaser_sim_env_steps_total" in before
    steps = metric(before, "chaser_sim_env_steps_total")
    client.step(ready_env, ACTION)
    assert metric(metrics_text(server.url), "chaser_sim_env_steps_total") == steps + 1
    client.step_batch({ready_env: ACTION})
    assert metric(metrics_text(server.url), "chaser_sim_env_steps_total") == steps + 2


# ---- 2. env lifecycle ---------------------------------------------------------------


def test_create_with_empty_body_gives_defaults(server: LocalSimServer, client: SimClient) -> None:
    reply = raw(server.url, "POST", "/v1/envs", b"{}", JSON)
    assert reply.status == 201, reply.body[:300]
    env = EnvCreated.model_validate_json(reply.body)
    try:
        assert env.env_id
        assert env.protocol_version == PROTOCOL_VERSION
        assert env.config == EnvConfig()
        cam = env.camera
        assert (cam.width, cam.height) == (640, 480)
        assert cam.fx == pytest.approx(320 / math.tan(math.radians(40)), abs=1e-6)
        assert cam.fx == pytest.approx(381.4, abs=0.05)
        assert cam.fy == pytest.approx(cam.fx)
        assert (cam.cx, cam.cy) == (320, 240)
        assert env.observation_space.shape == [5, 8]
        assert env.action_space.shape == [4]
        assert env.action_space.low == [-1.0] * 4
        assert env.action_space.high == [1.0] * 4
    finally:
        client.delete_env(env.env_id)


def test_create_with_config_is_echoed(server: LocalSimServer, client: SimClient) -> None:
    config = {"scenario": "zigzag", "seed": 3, "camera": {"width": 320, "height": 240}}
    reply = raw(server.url, "POST", "/v1/envs", json.dumps(config).encode(), JSON)
    assert reply.status == 201, reply.body[:300]
    data = reply.json()
    try:
        assert data["config"]["scenario"] == "zigzag"
        assert data["config"]["seed"] == 3
        assert data["config"]["camera"]["width"] == 320
        assert data["config"]["camera"]["height"] == 240
        assert data["camera"]["width"] == 320
        assert data["camera"]["height"] == 240
        assert data["camera"]["cx"] == 160
        assert data["camera"]["cy"] == 120
        assert data["camera"]["fx"] == pytest.approx(160 / math.tan(math.radians(40)))
        client.reset(data["env_id"])
        frame = decode(client.render(data["env_id"]))
        assert frame.shape == (240, 320, 3)
    finally:
        client.delete_env(data["env_id"])


def test_textured_scenery_renders_textured_ground_over_http(
    server: LocalSimServer, client: SimClient
) -> None:
    camera = {"width": 160, "height": 120}
    frames = []
    for scenery in ("plain", "textured"):
        config = {"seed": 3, "camera": camera, "scenery": scenery}
        reply = raw(server.url, "POST", "/v1/envs", json.dumps(config).encode(), JSON)
        assert reply.status == 201, reply.body[:300]
        env_id = reply.json()["env_id"]
        try:
            assert reply.json()["config"]["scenery"] == scenery
            client.reset(env_id)
            frames.append(decode(client.render(env_id)).astype(float))
        finally:
            client.delete_env(env_id)
    ground = [frame[-30:].reshape(-1, 3).std(axis=0) for frame in frames]
    assert ground[0].max() < 1.0 and ground[1].min() > 5.0  # flat, then textured
    bad = raw(server.url, "POST", "/v1/envs", b'{"scenery": "grass"}', JSON)
    assert_error(bad, 422, "validation_error", field="scenery")


def test_list_describe_delete_lifecycle(server: LocalSimServer, client: SimClient) -> None:
    env = client.create_env(EnvConfig(scenario=ScenarioName.CIRCULAR))
    listed = {e.env_id: e for e in client.list_envs().envs}
    assert env.env_id in listed
    assert listed[env.env_id].scenario == "circular"
    assert listed[env.env_id].step == 0

    reply = raw(server.url, "GET", f"/v1/envs/{env.env_id}")
    assert reply.status == 200
    assert EnvCreated.model_validate_json(reply.body) == env

    reply = raw(server.url, "DELETE", f"/v1/envs/{env.env_id}")
    assert reply.status == 204
    assert reply.body == b""
    assert_error(raw(server.url, "GET", f"/v1/envs/{env.env_id}"), 404, "env_not_found")
    assert_error(raw(server.url, "DELETE", f"/v1/envs/{env.env_id}"), 404, "env_not_found")
    assert env.env_id not in {e.env_id for e in client.list_envs().envs}


# ---- 3. reset and step --------------------------------------------------------------


def test_reset_observation_at_spawn(
    server: LocalSimServer, make_env: Callable[..., EnvCreated]
) -> None:
    env_id = make_env(**STABLE).env_id
    reply = raw(server.url, "POST", f"/v1/envs/{env_id}/reset", b"{}", JSON)
    assert reply.status == 200, reply.body[:300]
    data = reply.json()
    obs = data["observation"]
    numbers = ["x_low", "y_low", "x_high", "y_high", "v_x", "v_y", "v_z", "yaw"]
    assert set(obs) == {*numbers, "visible"}
    assert all(isinstance(obs[k], float | int) and not isinstance(obs[k], bool) for k in numbers)
    assert obs["visible"] is True
    assert 0 <= obs["x_low"] < obs["x_high"] <= 1
    assert 0 <= obs["y_low"] < obs["y_high"] <= 1
    state = data["state"]
    assert len(state) == 5
    assert all(len(row) == 8 for row in state)
    for row in state:  # the stack starts as copies of the spawn observation (float32)
        assert row == pytest.approx([obs[k] for k in numbers], abs=1e-6)
    info = data["info"]
    assert info["true_box"] is not None
    assert info["visible"] is True
    assert info["step"] == 0
    assert info["episode"] == 1
    assert 3 <= info["distance_m"] <= 40


def test_reset_with_seed_is_reproducible(client: SimClient, ready_env: str) -> None:
    first = client.reset(ready_env, seed=1234)
    client.step(ready_env, ACTION)
    second = client.reset(ready_env, seed=1234)
    assert second.state == first.state
    assert second.observation == first.observation
    assert second.info.chaser == first.info.chaser
    assert second.info.intruder == first.info.intruder
    assert second.info.episode == first.info.episode + 1
    other = client.reset(ready_env, seed=4321)
    assert other.state != first.state


def test_step_reward_and_counters(server: LocalSimServer, ready_env: str) -> None:
    for expected_step in range(1, 6):
        reply = raw(
            server.url,
            "POST",
            f"/v1/envs/{ready_env}/step",
            json.dumps({"action": ACTION}).encode(),
            JSON,
        )
        assert reply.status == 200, reply.body[:300]
        data = reply.json()
        terms = data["reward_terms"]
        weighted = 0.4 * terms["track"] + 0.4 * terms["align"] + 0.2 * terms["penalty"]
        assert abs(data["reward"] - weighted) <= 1e-9
        assert abs(terms["total"] - data["reward"]) <= 1e-9
        assert type(data["terminated"]) is bool
        assert type(data["truncated"]) is bool
        assert data["terminated"] is False
        assert data["truncated"] is False
        assert data["info"]["step"] == expected_step
        assert data["info"]["time_s"] == pytest.approx(0.1 * expected_step)
        assert len(data["state"]) == 5
        StepResult.model_validate(data)


# ---- 4. batched step ----------------------------------------------------------------


def test_batch_step_results_in_request_order(
    client: SimClient, make_env: Callable[..., EnvCreated]
) -> None:
    ids = [make_env(**STABLE).env_id for _ in range(3)]
    for env_id in ids:
        client.reset(env_id)
    order = [ids[2], ids[0], ids[1]]  # not sorted: the server locks in id order, answers in ours
    result = client.step_batch({env_id: ACTION for env_id in order})
    assert [r.env_id for r in result.results] == order
    assert all(r.info.step == 1 for r in result.results)
    again = client.step_batch({env_id: ACTION for env_id in reversed(order)})
    assert [r.env_id for r in again.results] == list(reversed(order))
    assert all(r.info.step == 2 for r in again.results)


def test_batch_with_unknown_env_is_404_and_steps_nothing(
    server: LocalSimServer, client: SimClient, make_env: Callable[..., EnvCreated]
) -> None:
    ids = [make_env(**STABLE).env_id for _ in range(2)]
    for env_id in ids:
        client.reset(env_id)
    items = [{"env_id": e, "action": ACTION} for e in (ids[0], UNKNOWN_ENV, ids[1])]
    reply = raw(server.url, "POST", "/v1/step", json.dumps({"items": items}).encode(), JSON)
    body = assert_error(reply, 404, "env_not_found")
    assert UNKNOWN_ENV in body.message
    for env_id in ids:
        assert client.step(env_id, ACTION).info.step == 1


def test_batch_with_env_needing_reset_is_409_and_steps_nothing(
    server: LocalSimServer, client: SimClient, make_env: Callable[..., EnvCreated]
) -> None:
    ready = make_env(**STABLE).env_id
    client.reset(ready)
    fresh = make_env(**STABLE).env_id  # never reset
    items = [{"env_id": e, "action": ACTION} for e in (ready, fresh)]
    reply = raw(server.url, "POST", "/v1/step", json.dumps({"items": items}).encode(), JSON)
    assert_error(reply, 409, "needs_reset")
    assert client.step(ready, ACTION).info.step == 1


def test_batch_with_duplicate_env_is_422(
    server: LocalSimServer, ready_env: str, client: SimClient
) -> None:
    items = [{"env_id": ready_env, "action": ACTION}] * 2
    reply = raw(server.url, "POST", "/v1/step", json.dumps({"items": items}).encode(), JSON)
    body = assert_error(reply, 422, "invalid_config")
    assert ready_env in body.message
    assert "more than once" in body.message
    assert client.step(ready_env, ACTION).info.step == 1


# ---- 5. render ----------------------------------------------------------------------


def test_render_png_and_jpeg(server: LocalSimServer, ready_env: str) -> None:
    png = raw(server.url, "GET", f"/v1/envs/{ready_env}/render?format=png")
    assert png.status == 200
    assert png.headers["content-type"] == "image/png"
    assert decode(png.body).shape == (480, 640, 3)
    jpeg = raw(server.url, "GET", f"/v1/envs/{ready_env}/render?format=jpeg")
    assert jpeg.status == 200
    assert jpeg.headers["content-type"] == "image/jpeg"
    assert jpeg.body[:2] == b"\xff\xd8"
    assert decode(jpeg.body).shape == (480, 640, 3)
    default = raw(server.url, "GET", f"/v1/envs/{ready_env}/render")
    assert default.headers["content-type"] == "image/png"


def test_render_boxes_draws_the_green_true_box(client: SimClient, ready_env: str) -> None:
    true_box = client.step(ready_env, [0, 0, 0, 0]).info.true_box
    assert true_box is not None
    plain = decode(client.render(ready_env, "png", boxes=False)).astype(int)
    boxed = decode(client.render(ready_env, "png", boxes=True)).astype(int)
    changed = np.any(plain != boxed, axis=2)
    assert changed.any(), "boxes=true drew nothing"
    # Every changed pixel is the box colour (B, G, R) = (60, 220, 60) ...
    assert (boxed[changed] == [60, 220, 60]).all()
    # ... and the changed pixels outline the true box.
    ys, xs = np.nonzero(changed)
    assert xs.min() == pytest.approx(true_box.x_low * 640, abs=2)
    assert xs.max() == pytest.approx(true_box.x_high * 640, abs=2)
    assert ys.min() == pytest.approx(true_box.y_low * 480, abs=2)
    assert ys.max() == pytest.approx(true_box.y_high * 480, abs=2)


def test_render_bad_format_is_422(server: LocalSimServer, ready_env: str) -> None:
    reply = raw(server.url, "GET", f"/v1/envs/{ready_env}/render?format=gif")
    assert_error(reply, 422, "validation_error", field="format")


def test_render_before_reset_is_409(
    server: LocalSimServer, make_env: Callable[..., EnvCreated]
) -> None:
    env_id = make_env(**STABLE).env_id
    assert_error(raw(server.url, "GET", f"/v1/envs/{env_id}/render"), 409, "needs_reset")


# ---- 6. errors ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        pytest.param("POST", "/v1/envs/{id}/reset", b"{}", id="reset"),
        pytest.param("POST", "/v1/envs/{id}/step", ZERO, id="step"),
        pytest.param("GET", "/v1/envs/{id}/render", None, id="render"),
        pytest.param("GET", "/v1/envs/{id}", None, id="describe"),
        pytest.param("DELETE", "/v1/envs/{id}", None, id="delete"),
    ],
)
def test_unknown_env_is_404(
    server: LocalSimServer, method: str, path: str, body: bytes | None
) -> None:
    reply = raw(server.url, method, path.format(id=UNKNOWN_ENV), body, JSON if body else None)
    error = assert_error(reply, 404, "env_not_found")
    assert UNKNOWN_ENV in error.message


def test_step_before_reset_is_409(
    server: LocalSimServer, make_env: Callable[..., EnvCreated]
) -> None:
    env_id = make_env(**STABLE).env_id
    assert_error(raw(server.url, "POST", f"/v1/envs/{env_id}/step", ZERO, JSON), 409, "needs_reset")


@pytest.mark.parametrize(
    "body",
    [
        pytest.param(b'{"action":[0,0,0]}', id="length-3"),
        pytest.param(b'{"action":[0,0,0,0,0]}', id="length-5"),
        pytest.param(b'{"action":[1.5,0,0,0]}', id="above-1"),
        pytest.param(b'{"action":[0,-1.01,0,0]}', id="below-minus-1"),
        pytest.param(b'{"action":[NaN,0,0,0]}', id="nan"),
        pytest.param(b'{"action":[0,Infinity,0,0]}', id="infinity"),
        pytest.param(b'{"action":[0,0,-Infinity,0]}', id="minus-infinity"),
        pytest.param(b'{"action":[0,0,0,1e400]}', id="overflow"),
        pytest.param(b"{}", id="missing"),
    ],
)
def test_invalid_action_is_422_naming_action(
    server: LocalSimServer, client: SimClient, ready_env: str, body: bytes
) -> None:
    reply = raw(server.url, "POST", f"/v1/envs/{ready_env}/step", body, JSON)
    assert_error(reply, 422, "validation_error", field="action")
    # The rejected action never reached the env.
    assert client.step(ready_env, ACTION).info.step == 1


def test_unknown_config_field_is_422_naming_it(server: LocalSimServer) -> None:
    reply = raw(server.url, "POST", "/v1/envs", b'{"bogus": 1}', JSON)
    body = assert_error(reply, 422, "validation_error", field="bogus")
    assert any(d.loc == ["bogus"] and d.type == "extra_forbidden" for d in body.details)


def test_invalid_json_is_400(server: LocalSimServer, ready_env: str) -> None:
    reply = raw(server.url, "POST", f"/v1/envs/{ready_env}/step", b'{"action": [0,', JSON)
    body = assert_error(reply, 400, "invalid_json")
    assert any(d.type == "json_invalid" for d in body.details)


def test_wrong_content_type_is_415(server: LocalSimServer, ready_env: str) -> None:
    reply = raw(server.url, "POST", f"/v1/envs/{ready_env}/step", ZERO, "text/plain")
    assert_error(reply, 415, "unsupported_media_type")
    reply = raw(server.url, "POST", "/v1/envs", b"{}", None)  # a body with no content type
    assert_error(reply, 415, "unsupported_media_type")


def test_body_over_max_body_is_413(tight: LocalSimServer) -> None:
    at_limit = b"{}" + b" " * (TIGHT_MAX_BODY - 2)
    reply = raw(tight.url, "POST", "/v1/envs", at_limit, JSON)
    assert reply.status == 201, reply.body[:300]
    assert raw(tight.url, "DELETE", f"/v1/envs/{reply.json()['env_id']}").status == 204

    over = json.dumps({"scenario": "zigzag", "pad": "x" * TIGHT_MAX_BODY}).encode()
    assert_error(raw(tight.url, "POST", "/v1/envs", over, JSON), 413, "request_entity_too_large")
    assert raw(tight.url, "GET", "/healthz").status == 200


def test_chunked_body_over_max_body_is_413(tight: LocalSimServer) -> None:
    chunks = [b'{"seed": 5}', b" " * TIGHT_MAX_BODY, b" " * TIGHT_MAX_BODY]
    reply = raw(tight.url, "POST", "/v1/envs", iter(chunks), JSON)
    if reply.status == 201:  # accepted: do not leave it holding a slot of the cap
        raw(tight.url, "DELETE", f"/v1/envs/{reply.json()['env_id']}")
    assert_error(reply, 413, "request_entity_too_large")


def test_unknown_route_is_404_json(server: LocalSimServer) -> None:
    assert_error(raw(server.url, "GET", "/v1/nope"), 404, "not_found")
    assert_error(raw(server.url, "POST", "/v2/envs", b"{}", JSON), 404, "not_found")


def test_wrong_method_is_405_json(server: LocalSimServer) -> None:
    assert_error(raw(server.url, "PUT", "/v1/envs", b"{}", JSON), 405, "method_not_allowed")
    assert_error(raw(server.url, "POST", "/healthz"), 405, "method_not_allowed")


def test_405_carries_allow_header(server: LocalSimServer) -> None:
    reply = raw(server.url, "PUT", "/v1/envs", b"{}", JSON)
    assert reply.status == 405
    allowed = {m.strip() for m in reply.headers.get("allow", "").split(",")}
    assert {"GET", "POST"} <= allowed


def test_custom_scenario_without_waypoints_is_422(server: LocalSimServer) -> None:
    reply = raw(server.url, "POST", "/v1/envs", b'{"scenario": "custom"}', JSON)
    # A cross-field check: pydantic reports it with loc [] and names the field in msg.
    assert_error(reply, 422, "validation_error", field="waypoints")


def test_reset_to_custom_without_waypoints_is_422(
    server: LocalSimServer, client: SimClient, ready_env: str
) -> None:
    reply = raw(server.url, "POST", f"/v1/envs/{ready_env}/reset", b'{"scenario": "custom"}', JSON)
    assert_error(reply, 422, "invalid_config")
    assert client.step(ready_env, ACTION).info.step == 1  # the running episode is untouched


@pytest.mark.parametrize(
    "waypoints",
    [
        pytest.param([{"t": 0, "x": 0, "y": 0, "z": 10}], id="one-waypoint"),
        pytest.param(
            [{"t": 5, "x": 0, "y": 0, "z": 10}, {"t": 1, "x": 20, "y": 0, "z": 10}],
            id="times-decreasing",
        ),
    ],
)
def test_reset_with_invalid_waypoints_is_422(
    server: LocalSimServer, ready_env: str, waypoints: list[dict[str, float]]
) -> None:
    body = json.dumps({"scenario": "custom", "waypoints": waypoints}).encode()
    reply = raw(server.url, "POST", f"/v1/envs/{ready_env}/reset", body, JSON)
    if reply.status == 500:
        EXPECTED_500S.append("/v1/envs/<env_id>/reset")
    assert_error(reply, 422, field="waypoints")


def test_dt_not_whole_autopilot_updates_is_422(server: LocalSimServer) -> None:
    reply = raw(server.url, "POST", "/v1/envs", b'{"dt": 0.013}', JSON)
    # Cross-field (dt * autopilot_hz): loc is [], the message names dt.
    assert_error(reply, 422, "validation_error", field="dt")


# ---- 7. cap and TTL reaping (tight server) --------------------------------------------


def test_capacity_then_ttl_reaping(tight: LocalSimServer) -> None:
    with SimClient(tight.url, timeout_s=TIMEOUT_S) as c:
        assert wait_for(lambda: not c.list_envs().envs, 5.0), "tight server not empty"
        first = c.create_env(EnvConfig(**STABLE))
        second = c.create_env(EnvConfig(**STABLE))
        created_at = time.monotonic()
        reply = raw(tight.url, "POST", "/v1/envs", b"{}", JSON)
        assert_error(reply, 503, "capacity_exceeded")
        listing = c.list_envs()
        assert {e.env_id for e in listing.envs} == {first.env_id, second.env_id}
        assert listing.max_envs == 2

        assert wait_for(lambda: not c.list_envs().envs, 5.0), "idle envs were not reaped in 5 s"
        assert time.monotonic() - created_at >= 0.9  # not before the 1 s TTL
        for env in (first, second):
            assert_error(raw(tight.url, "GET", f"/v1/envs/{env.env_id}"), 404, "env_not_found")
        reply = raw(tight.url, "POST", f"/v1/envs/{first.env_id}/reset", b"{}", JSON)
        assert_error(reply, 404, "env_not_found")
        assert metric(metrics_text(tight.url), "chaser_sim_envs_reaped") >= 2

        again = c.create_env()
        c.reset(again.env_id)
        c.step(again.env_id, ACTION)
        c.delete_env(again.env_id)


# ---- 8. concurrency -----------------------------------------------------------------


def test_concurrent_steps_on_one_env_are_all_counted(
    server: LocalSimServer, client: SimClient, make_env: Callable[..., EnvCreated]
) -> None:
    env_a = make_env(**STABLE).env_id
    env_b = make_env(**STABLE).env_id
    client.reset(env_a)
    client.reset(env_b)
    threads_a, steps_each, steps_b = 4, 25, 30
    barrier = threading.Barrier(threads_a + 1, timeout=10)
    seen_a: list[int] = []
    seen_b: list[int] = []
    errors: list[BaseException] = []

    def stepper(env_id: str, count: int, seen: list[int]) -> None:
        try:
            with SimClient(server.url, timeout_s=TIMEOUT_S) as c:
                barrier.wait()
                for _ in range(count):
                    seen.append(c.step(env_id, ACTION).info.step)
        except BaseException as exc:  # collected and asserted in the main thread
            errors.append(exc)

    workers = [
        threading.Thread(target=stepper, args=(env_a, steps_each, seen_a)) for _ in range(threads_a)
    ]
    workers.append(threading.Thread(target=stepper, args=(env_b, steps_b, seen_b)))
    for w in workers:
        w.start()
    for w in workers:
        w.join(timeout=30)
    assert not any(w.is_alive() for w in workers), "a stepping thread hung"
    assert errors == []
    total = threads_a * steps_each
    # Every step of A was counted exactly once: no lost or doubled updates.
    assert sorted(seen_a) == list(range(1, total + 1))
    assert seen_b == list(range(1, steps_b + 1))
    assert client.step(env_a, ACTION).info.step == total + 1
    assert client.step(env_b, ACTION).info.step == steps_b + 1


def test_bad_request_to_one_env_does_not_disturb_another(
    server: LocalSimServer, client: SimClient, make_env: Callable[..., EnvCreated]
) -> None:
    env_a = make_env(**STABLE).env_id
    env_b = make_env(**STABLE).env_id
    client.reset(env_a)
    client.reset(env_b)
    for _ in range(3):
        client.step(env_b, ACTION)
    nan = raw(server.url, "POST", f"/v1/envs/{env_a}/step", b'{"action":[NaN,0,0,0]}', JSON)
    assert_error(nan, 422, "validation_error", field="action")
    garbage = raw(server.url, "POST", f"/v1/envs/{env_a}/step", b'{"action": [0,', JSON)
    assert_error(garbage, 400, "invalid_json")
    after_b = client.step(env_b, ACTION)
    assert after_b.info.step == 4
    assert all(math.isfinite(x) for x in after_b.observation.vector())
    assert client.step(env_a, ACTION).info.step == 1


# ---- 9. still alive -----------------------------------------------------------------


def test_normal_server_survived_everything(server: LocalSimServer) -> None:
    assert server.process is not None
    assert server.process.poll() is None, "the server process exited"
    reply = raw(server.url, "GET", "/healthz")
    assert reply.status == 200
    assert reply.json() == {"status": "ok"}
    # No request crashed into the catch-all 500 handler, beyond those the known-bug
    # tests above provoked on purpose.
    text = metrics_text(server.url)
    crashes = re.findall(
        r'^chaser_sim_requests_total\{route="([^"]*)",status="500"\} (\S+)$', text, re.MULTILINE
    )
    counted = sorted(route for route, n in crashes for _ in range(int(float(n))))
    assert counted == sorted(EXPECTED_500S)
