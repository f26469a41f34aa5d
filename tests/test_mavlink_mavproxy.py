"""A real ground station, MAVProxy, flies the sim's vehicle endpoint.

MAVProxy takes the link as a vehicle after one valid heartbeat. Its ``--cmd``
commands run before that heartbeat and are lost, so it is scripted through stdin
with delays and bounded by ``timeout``; it is judged by its console log (what it
printed; its exit code after ``exit`` is not meaningful) and by the vehicle's state.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from sim_server.copter import CopterMode
from sim_server.env import ChaseEnv
from sim_server.mavlink_vehicle import (
    MavlinkVehicle,
    VehicleConfig,
    lone_env_holder,
    vehicle_env_config,
)

MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))
TIMEOUT = shutil.which("timeout")
SCRIPT = (  # (seconds to wait first, line to type)
    (3.0, "set param_ftp false"),
    (1.0, "mode GUIDED"),
    (2.0, "arm throttle"),
    (2.0, "exit"),
)


@pytest.fixture
def vehicle() -> Iterator[MavlinkVehicle]:
    env = ChaseEnv(vehicle_env_config(seed=4))
    config = VehicleConfig(url="tcpin:127.0.0.1:0")
    with MavlinkVehicle(lone_env_holder(env), config) as v:
        yield v
    env.close()


@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py not installed (pip install mavproxy)")
@pytest.mark.skipif(TIMEOUT is None, reason="coreutils timeout not found")
def test_mavproxy_switches_to_guided_and_arms(vehicle: MavlinkVehicle, tmp_path: Path) -> None:
    assert MAVPROXY is not None and TIMEOUT is not None
    master = f"tcp:127.0.0.1:{vehicle.link.bound_port}"
    cmd = [TIMEOUT, "30", MAVPROXY, "--master", master, "--nodtr", "--state-basedir", str(tmp_path)]
    proc = subprocess.Popen(
        cmd,
        cwd=tmp_path,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdin is not None
    try:
        for delay, line in SCRIPT:
            time.sleep(delay)
            proc.stdin.write(line + "\n")
            proc.stdin.flush()
        out, _ = proc.communicate(timeout=35)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    for expected in (
        "Detected vehicle 1:1",
        "Got COMMAND_ACK: DO_SET_MODE: ACCEPTED",
        "Mode GUIDED",
        "Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED",
        "ARMED",
    ):
        assert expected in out, f"{expected!r} not in MAVProxy's output:\n{out[-3000:]}"
    assert vehicle.copter.mode is CopterMode.GUIDED and vehicle.copter.armed
