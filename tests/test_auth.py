"""The shared bearer token (``CHASER_TOKEN``) on real servers over loopback.

Servers started once for the module: a detector and a sim that both hold the token
(the sim's default detector is that detector), and a sim without a token pointed at
the same detector, to show the detector refuses a sim that does not send it. Every
route of both OpenAPI tables is tried without a token, with a wrong one and (for the
public ones) without any; the clients are tried with the token from their argument
and from the environment.
"""

from __future__ import annotations

import http.client
import json
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from pydantic import ValidationError

from detector_service.client import DetectorClient, DetectorRequestError
from detector_service.local_server import LocalDetectorServer
from detector_service.settings import DetectorServerSettings
from shared_schemas.auth import (
    TOKEN_ENV,
    auth_headers,
    presented_token,
    resolve_token,
    token_from_env,
    token_matches,
)
from shared_schemas.config import EnvConfig
from shared_schemas.openapi import DETECTOR_ROUTES, SIM_ROUTES, Route, build_openapi
from shared_schemas.sim import ErrorBody
from sim_server.settings import SimServerSettings
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient, SimClientError

TOKEN = "s3cret-token-ü"
"""Non-ASCII on purpose: the comparison is on bytes."""
HTTP_TOKEN = "s3cret-token-42"
"""What goes in headers (HTTP header values are Latin-1)."""
CAMERA = {"width": 64, "height": 48}


@dataclass
class Deployment:
    detector: str
    sim: str
    sim_without_token: str


@pytest.fixture(scope="module")
def deployment(
    fresh_weights: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Deployment]:
    logs = tmp_path_factory.mktemp("auth")
    env = {TOKEN_ENV: HTTP_TOKEN}
    detector = LocalDetectorServer(fresh_weights, log_path=logs / "det.log", env=env)
    detector.start()
    args = ["--detector-url", detector.url]
    sim = LocalSimServer(args, log_path=logs / "sim.log", env=env)
    plain = LocalSimServer(args, log_path=logs / "plain.log", env={TOKEN_ENV: ""})
    try:
        sim.start()
        plain.start()
        yield Deployment(detector.url, sim.url, plain.url)
    finally:
        for server in (plain, sim, detector):
            server.stop()


def call(
    url: str, method: str, path: str, headers: dict[str, str] | None = None
) -> tuple[int, dict[str, str], bytes]:
    parts = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname or "", parts.port, timeout=10)
    try:
        body = b"{}" if method in ("POST", "PUT") else None
        sent = {"Content-Type": "application/json", **(headers or {})}
        conn.request(method, path, body=body, headers=sent)
        response = conn.getresponse()
        return response.status, {k.lower(): v for k, v in response.getheaders()}, response.read()
    finally:
        conn.close()


def concrete(route: Route) -> str:
    return route.path.replace("{env_id}", "0123456789abcdef")


# ---- helpers and settings (no server) ---------------------------------------------------


def test_bearer_header_parsing_and_constant_time_comparison() -> None:
    assert presented_token("Bearer abc") == "abc"
    assert presented_token("bearer   abc  ") == "abc"
    assert presented_token("Basic abc") is None
    assert presented_token("Bearer ") is None
    assert presented_token(None) is None
    assert token_matches(TOKEN, TOKEN)
    assert not token_matches(TOKEN[:-1], TOKEN)
    assert not token_matches(None, TOKEN)
    assert auth_headers("t") == {"Authorization": "Bearer t"}
    assert auth_headers(None) == {}


def test_token_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    assert token_from_env() is None and resolve_token(None) is None
    monkeypatch.setenv(TOKEN_ENV, "  ")
    assert token_from_env() is None, "an empty CHASER_TOKEN means no token"
    monkeypatch.setenv(TOKEN_ENV, "abc")
    assert resolve_token(None) == "abc"
    assert resolve_token("") is None, "an explicit empty token sends none"
    assert resolve_token("xyz") == "xyz"


def test_settings_read_the_environment_and_flags_beat_it() -> None:
    environ = {
        "CHASER_SIM_HOST": "0.0.0.0",
        "CHASER_SIM_PORT": "8111",
        "CHASER_SIM_THREADS": "3",
        "CHASER_SIM_MAVLINK_HOSTS": "127.0.0.1, 198.18.0.9",
        "CHASER_SIM_ACCESS_LOG": "true",
        "CHASER_DETECTOR_URL": "http://detector:8200",
        TOKEN_ENV: "zq-7781",
    }
    sim = SimServerSettings.from_env(environ=environ)
    assert (sim.host, sim.port, sim.threads, sim.access_log) == ("0.0.0.0", 8111, 3, True)
    assert sim.mavlink_hosts == ["127.0.0.1", "198.18.0.9"]
    assert sim.detector_url == "http://detector:8200"
    assert sim.token_value == "zq-7781"
    assert "zq-7781" not in repr(sim), "the token is a secret: never printed"
    assert SimServerSettings.from_env({"port": 9000}, environ=environ).port == 9000
    assert SimServerSettings.from_env(environ={}).host == "127.0.0.1", "loopback by default"
    with pytest.raises(ValidationError, match="port"):
        SimServerSettings.from_env(environ={"CHASER_SIM_PORT": "eighty"})
    det = DetectorServerSettings.from_env(
        environ={"CHASER_DETECTOR_PORT": "8222", "CHASER_DETECTOR_WORKERS": "2", TOKEN_ENV: ""}
    )
    assert (det.port, det.workers, det.token_value) == (8222, 2, None)
    names = SimServerSettings.env_names()
    assert names["token"] == TOKEN_ENV and names["max_envs"] == "CHASER_SIM_MAX_ENVS"
    assert "mavlink_env" not in names, "nested configs come from files, not variables"


def test_openapi_marks_every_protected_route() -> None:
    for routes in (SIM_ROUTES, DETECTOR_ROUTES):
        doc = build_openapi("t", "0", routes)
        assert "bearerToken" in doc["components"]["securitySchemes"]
        for route in routes:
            op = doc["paths"][route.path][route.method]
            if route.public:
                assert "security" not in op and "401" not in op["responses"]
            else:
                assert {"bearerToken": []} in op["security"] and "401" in op["responses"]
    public = {r.path for r in SIM_ROUTES if r.public}
    assert "/healthz" in public


# ---- servers ------------------------------------------------------------------------


@pytest.mark.parametrize("service", ["sim", "detector"])
def test_every_route_but_the_public_ones_needs_the_token(
    deployment: Deployment, service: str
) -> None:
    url = deployment.sim if service == "sim" else deployment.detector
    routes = SIM_ROUTES if service == "sim" else DETECTOR_ROUTES
    for route in routes:
        method, path = route.method.upper(), concrete(route)
        status, headers, body = call(url, method, path)
        if route.public:
            assert status == 200, f"{method} {path} must stay open (probes)"
            continue
        assert status == 401, f"{method} {path} answered {status} without a token"
        error = ErrorBody.model_validate_json(body)
        assert error.error == "unauthorized" and TOKEN_ENV in error.message
        assert headers["www-authenticate"].startswith("Bearer")
        status, headers, body = call(url, method, path, {"Authorization": "Bearer nope"})
        assert status == 401, f"{method} {path} took a wrong token"
        assert 'error="invalid_token"' in headers["www-authenticate"]
        status, _, _ = call(url, method, path, {"Authorization": f"Basic {HTTP_TOKEN}"})
        assert status == 401
        status, _, _ = call(url, method, path, auth_headers(HTTP_TOKEN))
        assert status != 401, f"{method} {path} refused the right token"
    # Without the token, an unknown route is no different from a known one.
    assert call(url, "GET", "/no/such/route")[0] == 401
    assert call(url, "GET", "/no/such/route", auth_headers(HTTP_TOKEN))[0] == 404


def test_sim_client_sends_the_token_from_its_argument_or_the_environment(
    deployment: Deployment, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    with SimClient(deployment.sim, timeout_s=10, token=HTTP_TOKEN) as client:
        assert client.info().service == "chaser-sim"
    with SimClient(deployment.sim, timeout_s=10) as client, pytest.raises(SimClientError) as no:
        client.info()
    assert no.value.status == 401
    monkeypatch.setenv(TOKEN_ENV, HTTP_TOKEN)
    with SimClient(deployment.sim, timeout_s=10) as client:
        assert client.list_envs().max_envs > 0
        assert client.health().status == "ok"
    with SimClient(deployment.sim, timeout_s=10, token="") as client:
        assert client.health().status == "ok", "health needs no token"
        with pytest.raises(SimClientError):
            client.list_envs()


def test_detector_client_sends_the_token(
    deployment: Deployment, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    with DetectorClient(deployment.detector, token=HTTP_TOKEN) as client:
        assert client.info().service == "chaser-detector"
    with DetectorClient(deployment.detector) as client, pytest.raises(DetectorRequestError) as no:
        client.info()
    assert no.value.status == 401
    monkeypatch.setenv(TOKEN_ENV, HTTP_TOKEN)
    with DetectorClient(deployment.detector) as client:
        assert client.info().limits.max_batch > 0


def test_the_sim_sends_its_token_to_its_default_detector(deployment: Deployment) -> None:
    config = {"camera": CAMERA, "seed": 3, "scenario": "straight", "observation_mode": "detector"}
    with SimClient(deployment.sim, timeout_s=20, token=HTTP_TOKEN) as client:
        created = client.create_env(config_of(config))
        assert created.config.detector.url == deployment.detector, "the server's detector"
        client.reset(created.env_id, seed=1)
        step = client.step(created.env_id, [0.0, 0.0, 0.0, 0.0])
        assert step.info.detector_latency_ms is not None, "the frame went to the detector"
        client.delete_env(created.env_id)
        # A URL the client names is kept.
        named = client.create_env(config_of({**config, "detector": {"url": "http://127.0.0.1:9"}}))
        assert named.config.detector.url == "http://127.0.0.1:9"
        client.delete_env(named.env_id)
    # A sim without the token reaches the same detector and is refused: 502 naming why.
    with SimClient(deployment.sim_without_token, timeout_s=20, token="") as client:
        env_id = client.create_env(config_of(config)).env_id
        with pytest.raises(SimClientError) as refused:
            client.reset(env_id, seed=1)
        assert refused.value.status == 502
        assert refused.value.body is not None and "401" in refused.value.body.message
        client.delete_env(env_id)


def config_of(fields: dict[str, object]) -> EnvConfig:
    return EnvConfig.model_validate(json.loads(json.dumps(fields)))
