"""Bad input the API tests do not already send, and the 5xx the fuzzer found, pinned.

Against real servers on free loopback ports (a sim server with default
limits, a detector service with a freshly initialised model). docs/hardening.md's bad-input
table names the test behind each row; most rows are in ``test_api.py`` and
``test_detector_service.py``, these add deep nesting, huge bodies at the default
limits, nested unknown fields, slow clients, and the fuzzer's finds:

* ``POST /v1/envs/{id}/mavlink`` with a port over 65535 (``udpin:h:93464``) or
  ``udpout:...:0`` answered 500 ``LinkError`` (the link string was parsed outside
  the error mapping); now the schema refuses both with a 422 naming ``url``.
* the same with ``speedup`` 5e-324 answered 500 ``OSError: Bad file descriptor``:
  the vehicle's tick period overflowed, its thread died and closed its socket, and
  the status read the closed socket's port. Now ``speedup`` >= 0.01 (422 naming it)
  and a link keeps its bound port, so a dead vehicle's status still answers.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from http_helpers import raw

from detector_service.client import DetectorClient
from detector_service.local_server import LocalDetectorServer
from shared_schemas.config import EnvConfig
from shared_schemas.sim import ErrorBody
from sim_server.mavlink_link import VehicleLink
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

JSON = "application/json"
TIMEOUT_S = 10.0
STABLE = EnvConfig(scenario="straight", seed=7, lost_limit=100_000)
DEFAULT_MAX_BODY = 1 << 20
"""``SimServerSettings.max_body_bytes``: the server below runs with the defaults."""


def post(url: str, path: str, body: bytes, content_type: str | None = JSON) -> tuple[int, Any]:
    """``raw``'s answer as (status, JSON): like curl, it reads a 413 that the server sent
    and closed on before the whole body was written (once a broken pipe here)."""
    reply = raw(url, "POST", path, body, content_type)
    return reply.status, reply.json()


def error(status: int, data: Any, code: str, field: str | None = None) -> ErrorBody:
    body = ErrorBody.model_validate(data)
    assert (status, body.status, body.error) == (body.status, status, code), data
    if field is not None:
        assert any(field in d.loc for d in body.details), data
    return body


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalSimServer]:
    server = LocalSimServer(log_path=tmp_path_factory.mktemp("bad") / "sim.log")
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def client(sim: LocalSimServer) -> Iterator[SimClient]:
    with SimClient(sim.url, timeout_s=TIMEOUT_S) as c:
        yield c


@pytest.fixture
def env_id(client: SimClient) -> Iterator[str]:
    eid = client.create_env(STABLE).env_id
    client.reset(eid)
    yield eid
    client.delete_env(eid)


# ---- the fuzzer's finds ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "field"),
    [
        pytest.param({"url": "udpin:127.0.0.1:93464"}, "url", id="port-over-65535"),
        pytest.param({"url": "tcpin:127.0.0.1:65536"}, "url", id="port-65536"),
        pytest.param({"url": "udpout:127.0.0.1:0"}, "url", id="udpout-port-0"),
        pytest.param({"speedup": 5e-324}, "speedup", id="speedup-denormal"),
        pytest.param({"speedup": 0.001}, "speedup", id="speedup-too-slow"),
    ],
)
def test_vehicle_attach_refuses_what_used_to_be_a_500(
    sim: LocalSimServer, client: SimClient, env_id: str, body: dict[str, Any], field: str
) -> None:
    status, data = post(sim.url, f"/v1/envs/{env_id}/mavlink", json.dumps(body).encode())
    error(status, data, "validation_error", field)
    assert status == 422
    assert client.step(env_id, [0.0, 0.0, 0.0, 0.0]).info.step == 1  # no vehicle took it


def test_a_closed_link_still_names_its_port() -> None:
    """What a dead vehicle's status reads: its link's port, after the socket is closed."""
    for url in ("udpin:127.0.0.1:0", "tcpin:127.0.0.1:0"):
        link = VehicleLink(url, system_id=1, component_id=1)
        port = link.bound_port
        link.close()
        assert port > 0 and link.bound_port == port
        assert link.bound_url == f"{url[:-1]}{port}"


# ---- bodies: nesting, size, unknown fields -------------------------------------------------


@pytest.mark.parametrize("depth", [1_000, 100_000])
def test_deeply_nested_json_is_400_not_a_stack_overflow(
    sim: LocalSimServer, client: SimClient, env_id: str, depth: int
) -> None:
    nested = b'{"action":' + b"[" * depth + b"]" * depth + b"}"
    status, data = post(sim.url, f"/v1/envs/{env_id}/step", nested)
    body = error(status, data, "invalid_json")
    assert status == 400 and "recursion limit" in body.details[0].msg
    objects = b'{"camera":' + b'{"a":' * depth + b"1" + b"}" * depth + b"}"
    status, data = post(sim.url, "/v1/envs", objects)
    error(status, data, "invalid_json")
    assert client.step(env_id, [0.0, 0.0, 0.0, 0.0]).info.step == 1


def test_huge_json_at_the_default_limit(
    sim: LocalSimServer, client: SimClient, env_id: str
) -> None:
    over = b'{"action": [' + b"0," * DEFAULT_MAX_BODY + b"0]}"
    status, data = post(sim.url, f"/v1/envs/{env_id}/step", over)
    error(status, data, "request_entity_too_large")
    assert status == 413
    # Just under the limit, parsed: a 4-number action given 300 000 numbers.
    under = b'{"action": [' + b"0," * 300_000 + b"0]}"
    assert len(under) < DEFAULT_MAX_BODY
    status, data = post(sim.url, f"/v1/envs/{env_id}/step", under)
    error(status, data, "validation_error", "action")
    assert client.step(env_id, [0.0, 0.0, 0.0, 0.0]).info.step == 1


def test_unknown_nested_field_is_422_naming_its_path(sim: LocalSimServer) -> None:
    status, data = post(sim.url, "/v1/envs", b'{"camera": {"width": 160, "zoom": 2}}')
    body = error(status, data, "validation_error")
    assert any(d.loc == ["camera", "zoom"] and d.type == "extra_forbidden" for d in body.details)


# ---- slow clients --------------------------------------------------------------------------


def _dribble(port: int, request: bytes, seconds: float, out: list[bytes]) -> None:
    """Send ``request`` a few bytes at a time over ``seconds``, then read the answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=seconds + TIMEOUT_S) as s:
        pieces = [request[i : i + 8] for i in range(0, len(request), 8)]
        for piece in pieces:
            s.sendall(piece)
            time.sleep(seconds / len(pieces))
        answer = b""
        while b"\r\n\r\n" not in answer or not answer.rstrip().endswith(b"}"):
            chunk = s.recv(65536)
            if not chunk:
                break
            answer += chunk
        out.append(answer)


@contextlib.contextmanager
def slow_clients(port: int, request: bytes, count: int, seconds: float) -> Iterator[list[bytes]]:
    """``count`` clients dribbling ``request`` meanwhile; their answers once all are done."""
    answers: list[bytes] = []
    threads = [
        threading.Thread(target=_dribble, args=(port, request, seconds, answers), daemon=True)
        for _ in range(count)
    ]
    for t in threads:
        t.start()
    yield answers
    for t in threads:
        t.join(timeout=seconds + 2 * TIMEOUT_S)
    assert not any(t.is_alive() for t in threads), "a slow client hung"


def test_slow_clients_do_not_hold_up_the_sim(sim: LocalSimServer, client: SimClient) -> None:
    """Three clients each taking 2 s to send one step; meanwhile another env steps
    at its usual pace, and the slow steps are answered in full when they arrive."""
    slow_env = client.create_env(STABLE).env_id
    fast_env = client.create_env(STABLE).env_id
    client.reset(slow_env)
    client.reset(fast_env)
    body = b'{"action": [0.1, 0, 0, 0]}'
    request = (
        f"POST /v1/envs/{slow_env}/step HTTP/1.1\r\nHost: x\r\nContent-Type: {JSON}\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    ).encode() + body
    port = int(sim.url.rsplit(":", 1)[1])
    try:
        with slow_clients(port, request, count=3, seconds=2.0) as answers:
            time.sleep(0.3)  # the slow clients are mid-request
            for i in range(20):
                assert client.step(fast_env, [0.0, 0.0, 0.0, 0.0]).info.step == i + 1
            # All 20 were answered while every slow request was still arriving.
            assert answers == [], "a slow request finished before the fast steps"
        assert len(answers) == 3
        assert all(a.startswith(b"HTTP/1.1 200") for a in answers), answers
        assert client.step(slow_env, [0.0, 0.0, 0.0, 0.0]).info.step == 4
    finally:
        client.delete_env(slow_env)
        client.delete_env(fast_env)


def test_a_client_that_stalls_mid_body_leaves_the_detector_working(fresh_weights: Path) -> None:
    with LocalDetectorServer(fresh_weights) as url, DetectorClient(url, timeout_s=TIMEOUT_S) as c:
        port = int(url.rsplit(":", 1)[1])
        stalled = []
        for _ in range(3):  # declare a 57 600-byte frame, send 100 bytes, then nothing
            s = socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT_S)
            s.sendall(
                b"POST /v1/detect?width=160&height=120 HTTP/1.1\r\nHost: x\r\n"
                b"Content-Type: application/octet-stream\r\nContent-Length: 57600\r\n\r\n"
                + bytes(100)
            )
            stalled.append(s)
        try:
            rgb = np.zeros((120, 160, 3), np.uint8)
            for _ in range(10):
                assert c.detect_response(rgb).width == 160
        finally:
            for s in stalled:
                s.close()  # gone for good, mid-body
        assert c.detect_response(rgb).height == 120
        assert c.health().status == "ok"
