"""Serving for real: server settings, graceful shutdown, request ids in both services' logs.

Real granian processes on loopback. The graceful-shutdown test sends SIGTERM while a
slow request (a 1920x1440 frame, rendered and PNG-encoded) is in flight and checks
the request still gets its whole answer and the server then exits cleanly by itself.
"""

from __future__ import annotations

import re
import signal
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from detector_service.local_server import LocalDetectorServer
from detector_service.serve import server as detector_server
from detector_service.settings import DetectorServerSettings
from shared_schemas.config import EnvConfig
from sim_server.serve import server as sim_server
from sim_server.settings import SimServerSettings
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

BIG_CAMERA = {"width": 1920, "height": 1440}


def test_server_settings_keep_envs_in_one_process(fresh_weights: Path) -> None:
    sim, loader = sim_server(SimServerSettings(threads=6, graceful_timeout_s=12))
    assert sim.workers == 1, "envs live in one process's memory"
    assert sim.blocking_threads == 6
    assert sim.workers_kill_timeout == 12
    assert (sim.bind_addr, sim.bind_port) == ("127.0.0.1", 8100), "loopback unless told otherwise"
    assert not sim.log_access, "the app writes its own access lines"
    assert callable(loader)
    det, _ = detector_server(DetectorServerSettings(workers=2, weights=fresh_weights))
    assert det.workers == 2 and det.bind_addr == "127.0.0.1"


def test_sigterm_lets_the_request_in_flight_finish(tmp_path: Path) -> None:
    server = LocalSimServer(["--graceful-timeout", "20"], log_path=tmp_path / "sim.log")
    server.start()
    try:
        assert server.process is not None
        with SimClient(server.url, timeout_s=60) as client:
            env_id = client.create_env(EnvConfig.model_validate({"camera": BIG_CAMERA})).env_id
            client.reset(env_id, seed=1)
        answer: dict[str, object] = {}

        def render() -> None:
            with SimClient(server.url, timeout_s=60) as slow:
                started = time.monotonic()
                answer["png"] = slow.render(env_id, fmt="png", boxes=True)
                answer["done"] = time.monotonic() - started

        thread = threading.Thread(target=render)
        thread.start()
        time.sleep(0.15)  # the request is on the server, rendering
        assert "done" not in answer, "the render must still be running when SIGTERM comes"
        server.process.send_signal(signal.SIGTERM)
        thread.join(timeout=60)
        assert not thread.is_alive()
        png = answer.get("png")
        assert isinstance(png, bytes), "the in-flight request got no answer"
        frame = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert frame is not None and frame.shape[:2] == (1440, 1920)
        assert server.process.wait(timeout=30) == 0, "a clean exit after the drain"
    finally:
        server.kill()
    log = (tmp_path / "sim.log").read_text()
    assert "Shutting down granian" in log


def test_request_ids_reach_both_services_logs(fresh_weights: Path, tmp_path: Path) -> None:
    det_log, sim_log = tmp_path / "det.log", tmp_path / "sim.log"
    with LocalDetectorServer(fresh_weights, ["--access-log"], log_path=det_log) as det_url:
        sim = LocalSimServer(["--access-log", "--detector-url", det_url], log_path=sim_log)
        with sim as sim_url, SimClient(sim_url, timeout_s=20) as client:
            config = {"camera": {"width": 64, "height": 48}, "observation_mode": "detector"}
            env_id = client.create_env(EnvConfig.model_validate(config)).env_id
            body = b'{"seed": 1}'
            path = f"/v1/envs/{env_id}/reset"
            status, headers = _post(client, path, body, {"X-Request-ID": "trace-7.a"})
            assert status == 200 and headers["x-request-id"] == "trace-7.a"
            # An id that is not tame is replaced by one of the server's own.
            status, headers = _post(client, path, body, {"X-Request-ID": "no spaces allowed"})
            assert status == 200 and re.fullmatch(r"[0-9a-f]{32}", headers["x-request-id"])
            replaced = headers["x-request-id"]
            # A step (answered by the plain-WSGI step routes) carries its id along too.
            step = f"/v1/envs/{env_id}/step"
            action = b'{"action": [0, 0, 0, 0]}'
            status, headers = _post(client, step, action, {"X-Request-ID": "trace-8.b"})
            assert status == 200 and headers["x-request-id"] == "trace-8.b"
            time.sleep(0.3)  # the log line may reach the file just after the answer
    sim_text, det_text = sim_log.read_text(), det_log.read_text()
    assert re.search(r"rid=trace-7\.a: .*\"POST /v1/envs/\w+/reset\" 200", sim_text), sim_text[
        -2000:
    ]
    assert re.search(r"rid=trace-7\.a: .*\"POST /v1/detect\?", det_text), "the id went along"
    assert f"rid={replaced}" in sim_text and f"rid={replaced}" in det_text
    assert re.search(r"rid=trace-8\.b: .*\"POST /v1/envs/\w+/step\" 200", sim_text)
    assert re.search(r"rid=trace-8\.b: .*\"POST /v1/detect\?", det_text), "the step's id went on"


def _post(
    client: SimClient, path: str, body: bytes, headers: dict[str, str]
) -> tuple[int, dict[str, str]]:
    conn = client._connection()
    response = conn.request("POST", path, body, {"Content-Type": "application/json", **headers})
    return response.status, response.headers


@pytest.mark.parametrize("service", ["sim", "detector"])
def test_a_bad_environment_variable_is_refused_naming_it(service: str, tmp_path: Path) -> None:
    import subprocess
    import sys

    variable = "CHASER_SIM_PORT" if service == "sim" else "CHASER_DETECTOR_PORT"
    run = subprocess.run(
        [sys.executable, "-m", "chaser", service, "serve"],
        env={"PATH": "/usr/bin:/bin", variable: "not-a-port"},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert run.returncode == 2
    assert "port" in run.stderr
