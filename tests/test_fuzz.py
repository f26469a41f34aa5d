"""schemathesis against each service's own ``/openapi.json``: zero 5xx is the bar.

Real servers on free loopback ports. The default run sends
``CHASER_FUZZ_REQUESTS`` (100) generated requests per service with seed
``CHASER_FUZZ_SEED`` (0), so CI is quick and repeatable; ``make fuzz`` sends 1 000
per service with a fresh seed. Every answer must be below 500, and every 4xx an
``ErrorBody``. Env ids in paths are a real, reset env half of the time, so steps,
resets and renders reach the env core instead of stopping at the 404; envs and
MAVLink vehicles the fuzzer creates are removed again at once, so the env cap is
never what answers. Each 5xx the fuzzer ever found is pinned as a plain regression
test in ``tests/test_bad_input.py``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import requests
from fuzzing import Record, Target, budget, fuzz, fuzz_seed
from schemathesis import Case, Response

from detector_service.local_server import LocalDetectorServer
from shared_schemas.config import CameraConfig, EnvConfig
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

# A small camera keeps the fuzzer's renders cheap; an episode that does not end by itself.
FIXED_ENV = EnvConfig(
    scenario="straight", seed=7, lost_limit=100_000, camera=CameraConfig(width=160, height=120)
)


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalSimServer]:
    server = LocalSimServer(log_path=tmp_path_factory.mktemp("fuzz") / "sim.log")
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def detector(
    fresh_weights: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[LocalDetectorServer]:
    log = tmp_path_factory.mktemp("fuzz") / "detector.log"
    server = LocalDetectorServer(fresh_weights, log_path=log)
    server.start()
    try:
        yield server
    finally:
        server.stop()


def sim_target(url: str, env_id: str, vehicle_env_id: str) -> Target:
    """Real ids for env routes; a separate env for the MAVLink routes, so a vehicle the
    fuzzer attaches never blocks the steps on the main one; ``DELETE`` of an env only
    ever gets invented ids (the fixed env must outlive the run)."""

    def path_parameters(method: str, path: str) -> dict[str, str] | None:
        if "{env_id}" not in path or (method == "DELETE" and path == "/v1/envs/{env_id}"):
            return None
        return {"env_id": vehicle_env_id if path.endswith("/mavlink") else env_id}

    def after(case: Case, response: Response, session: requests.Session) -> None:
        path, status = case.operation.path, response.status_code
        if case.method.upper() == "POST" and path == "/v1/envs" and status == 201:
            session.delete(f"{url}/v1/envs/{response.json()['env_id']}", timeout=10)
        elif path == "/v1/envs/{env_id}/mavlink" and status == 201:
            session.delete(f"{url}/v1/envs/{vehicle_env_id}/mavlink", timeout=10)
        elif status == 409 and case.path_parameters == {"env_id": env_id}:
            session.post(f"{url}/v1/envs/{env_id}/reset", json={}, timeout=10)

    return Target(url, path_parameters, after)


def assert_clean(record: Record, wanted: int) -> None:
    seed = fuzz_seed()
    print(f"\n{record.requests} requests in {record.seconds:.1f} s (seed {seed})\n{record.table()}")
    assert record.requests >= wanted, record.table()
    replay = f"replay: make fuzz FUZZ_SEED={seed}\n"
    assert not record.server_errors, replay + "\n".join(str(s) for s in record.server_errors[:20])
    assert not record.bad_error_bodies, "\n".join(str(s) for s in record.bad_error_bodies[:20])


def test_sim_server_answers_no_generated_request_with_a_5xx(sim: LocalSimServer) -> None:
    with SimClient(sim.url) as client:
        env_id = client.create_env(FIXED_ENV).env_id
        vehicle_env_id = client.create_env(FIXED_ENV).env_id
        client.reset(env_id)
        try:
            record = fuzz(sim_target(sim.url, env_id, vehicle_env_id), budget(), fuzz_seed())
            assert_clean(record, budget())
            # Both envs are still there and the main one still steps.
            client.reset(env_id)
            assert client.step(env_id, [0.0, 0.0, 0.0, 0.0]).info.step == 1
        finally:
            for eid in (env_id, vehicle_env_id):
                with contextlib.suppress(Exception):
                    client.delete_env(eid)
        assert client.list_envs().envs == [], "the fuzzer left envs behind"


def test_detector_service_answers_no_generated_request_with_a_5xx(
    detector: LocalDetectorServer,
) -> None:
    record = fuzz(Target(detector.url), budget(), fuzz_seed())
    assert_clean(record, budget())
    assert requests.get(f"{detector.url}/healthz", timeout=10).json() == {"status": "ok"}
