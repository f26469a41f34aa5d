"""The MAVLink bridge (``chaser fly``) flying real vehicles over loopback MAVLink.

* The shipped policy flies a real sim server's vehicle endpoint (server process,
  ``--mavlink udpout``) with the oracle box read over REST: it must keep the
  intruder in view on a short straight-flight chase, at the loop rate asked for.
* A stalled box source makes it hover and then land; a vanished vehicle is a lost
  link; every command is retried with confirmation + 1 until acknowledged (checked
  against a scripted MAVLink peer on a UDP socket).
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from mavlink_helpers import free_udp_port
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from shared_schemas.config import ActionLimits
from sim_server.env import ChaseEnv
from sim_server.mavlink_vehicle import (
    MavlinkVehicle,
    VehicleConfig,
    lone_env_holder,
    vehicle_env_config,
)
from trainer_client.autopilot import Autopilot, CommandRefused, CommandTimeout
from trainer_client.box_sources import BoxReading, SimOracleBoxes, find_vehicle_env
from trainer_client.local_server import LocalSimServer
from trainer_client.mavlink_bridge import (
    Bridge,
    BridgeConfig,
    SetpointShaper,
    StateStack,
    flight_controller,
)
from trainer_client.sim_client import SimClient, SimClientError

ALTITUDE_M = 8.0


def test_shipped_policy_keeps_the_intruder_in_view(tmp_path: Path) -> None:
    port = free_udp_port()
    env_file = tmp_path / "vehicle_env.json"
    env_file.write_text(json.dumps({"spawn": {"min_altitude_m": 8.0, "max_altitude_m": 8.0}}))
    args = ["--mavlink", f"udpout:127.0.0.1:{port}", "--mavlink-env", str(env_file)]
    with LocalSimServer([*args, "--mavlink-seed", "5"]) as url:
        env_id = find_vehicle_env(url)
        controller, env = flight_controller("shipped")
        config = BridgeConfig(
            mavlink=f"udpin:127.0.0.1:{port}", altitude_m=ALTITUDE_M, duration_s=8.0
        )
        report = Bridge(config, controller, env, SimOracleBoxes(url, env_id)).fly()
        assert report.reason == "duration", report
        assert report.ticks >= 70 and 9.0 <= report.rate_hz <= 11.0, report
        assert report.stalled_ticks <= 2 and report.nonfinite_actions == 0, report
        assert report.visible_ticks / report.ticks >= 0.8, report
        assert report.landed_sent

        with SimClient(url) as client:
            status, _, body = client.request("GET", f"/v1/envs/{env_id}/mavlink")
            vehicle = json.loads(body)
            assert status == 200 and vehicle["mode"] == "LAND" and vehicle["chase_started"]
            n, e, _ = vehicle["position_ned"]
            assert math.hypot(n, e) > 20.0, vehicle  # it chased (5 m/s intruder, 8 s)
            # (In view while chasing is the report's share above: once LAND is sent
            # the chaser stops and the intruder may well leave the frame.)
            # The env is the vehicle's while it flies: REST steps are refused.
            with pytest.raises(SimClientError) as refused:
                client.step(env_id, [0.0, 0.0, 0.0, 0.0])
            assert refused.value.status == 409


def test_shaper_scales_slews_and_zeros_bad_actions() -> None:
    shaper = SetpointShaper(ActionLimits())
    assert shaper.shape(np.array([1.0, -1.0, 0.5, 1.0])) == pytest.approx(
        [2.0, -2.0, 1.5, math.radians(90.0)]
    )
    assert shaper.shape(np.array([1.0, -1.0, 0.5, 0.0]))[:2] == pytest.approx([4.0, -4.0])
    assert shaper.shape(np.array([math.nan, 0, 0, 0])) == [0.0, 0.0, 0.0, 0.0]
    assert shaper.shape(np.array([1.0, 0, 0, 0]))[0] == pytest.approx(2.0)  # slew restarts
    stack = StateStack(5)
    stack.push(None, (1.0, 0.0, 0.0, 0.5))
    stack.push((0.4, 0.4, 0.6, 0.6), (2.0, 0.0, 0.0, 0.5))
    state = stack.state()
    assert state.shape == (5, 8) and state[0, 4] == 1.0 and state[-1, 0] == pytest.approx(0.4)


class StaleBoxes:
    """A box source that stalled: its only reading is from long ago."""

    name = "stale"

    def read(self) -> BoxReading:
        return BoxReading((0.45, 0.45, 0.55, 0.55), seen_at=0.0)

    def close(self) -> None:
        pass


class FreshBoxes:
    """A source that sees nothing, always fresh; after ``cut_after`` reads it runs ``cut``."""

    name = "fresh"

    def __init__(self, cut_after: int, cut: object) -> None:
        self.reads = 0
        self.cut_after = cut_after
        self.cut = cut
        self.cut_at = math.inf

    def read(self) -> BoxReading:
        self.reads += 1
        if self.reads == self.cut_after:
            self.cut_at = time.monotonic()
            threading.Thread(target=self.cut).start()  # type: ignore[arg-type]
        return BoxReading(None, time.monotonic())

    def close(self) -> None:
        pass


@pytest.fixture
def vehicle() -> Iterator[tuple[str, MavlinkVehicle]]:
    """An in-process vehicle (clock 3x the wall) sending to a free loopback UDP port."""
    env = ChaseEnv(vehicle_env_config(seed=2))
    port = free_udp_port()
    config = VehicleConfig(url=f"udpout:127.0.0.1:{port}", speedup=3.0)
    v = MavlinkVehicle(lone_env_holder(env), config)
    with v:
        yield f"udpin:127.0.0.1:{port}", v
    env.close()


def test_stalled_source_hovers_then_lands(vehicle: tuple[str, MavlinkVehicle]) -> None:
    url, v = vehicle
    controller, env = flight_controller("pid")
    config = BridgeConfig(mavlink=url, altitude_m=3.0, max_stall_s=1.5, duration_s=10.0)
    report = Bridge(config, controller, env, StaleBoxes()).fly()
    assert report.reason == "source_lost", report
    assert report.decisions == 0 and report.stalled_ticks == report.ticks >= 12, report
    assert report.landed_sent
    status = v.status()
    assert status.mode == "LAND"
    assert math.hypot(*status.velocity_ned[:2]) < 0.3  # zeros were flown, not the PID


def test_lost_link_is_reported(vehicle: tuple[str, MavlinkVehicle]) -> None:
    url, v = vehicle
    controller, env = flight_controller("pid")
    source = FreshBoxes(cut_after=10, cut=v.stop)
    config = BridgeConfig(
        mavlink=url, altitude_m=3.0, link_timeout_s=1.5, duration_s=20.0, command_timeout_s=0.3
    )
    started = time.monotonic()
    report = Bridge(config, controller, env, source).fly()
    assert report.reason == "link_lost", report
    assert not report.landed_sent  # nobody there to hear LAND
    ended = started + report.chase_s
    assert ended - source.cut_at < 1.5 + 1.0, ended - source.cut_at


class ScriptedVehicle:
    """A MAVLink peer on a UDP socket: heartbeats, and ACKs as the test scripts them."""

    def __init__(self, port: int, answer: dict[int, int | None]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.05)
        self.peer = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.answer = answer
        """confirmation -> result to ACK with (None: stay silent)."""
        self.confirmations: list[int] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _send(self, msg: object) -> None:
        self.sock.sendto(msg.pack(self.mav), self.peer)  # type: ignore[attr-defined]
        self.mav.seq = (self.mav.seq + 1) % 256

    def _run(self) -> None:
        parser = mavlink.MAVLink(None)
        beat = 0.0
        while not self._stop.is_set():
            if time.monotonic() - beat > 0.2:
                beat = time.monotonic()
                self._send(self.mav.heartbeat_encode(2, 3, 81, 0, 3))
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() != "COMMAND_LONG":
                    continue
                self.confirmations.append(msg.confirmation)
                result = self.answer.get(msg.confirmation)
                if result is not None:
                    self._send(self.mav.command_ack_encode(msg.command, result, 0, 0, 255, 191))

    def __enter__(self) -> ScriptedVehicle:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self.thread.join(2.0)
        self.sock.close()


@pytest.mark.parametrize(
    ("answer", "expect"),
    [
        ({1: 0}, None),  # the first try is lost: the second (confirmation 1) is ACCEPTED
        ({0: 4}, CommandRefused),  # FAILED
        ({}, CommandTimeout),  # silence after every retry
    ],
)
def test_commands_wait_for_their_ack_and_retry(
    answer: dict[int, int | None], expect: type[Exception] | None
) -> None:
    port = free_udp_port()
    ap = Autopilot(f"udpin:127.0.0.1:{port}", command_timeout_s=0.3, command_retries=3)
    with ScriptedVehicle(port, answer) as peer:
        ap.connect(5.0)
        assert (ap.target_system, ap.target_component) == (1, 1)
        if expect is None:
            ap.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert peer.confirmations == [0, 1]
        else:
            with pytest.raises(expect):
                ap.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            tries = 1 if expect is CommandRefused else 3
            assert peer.confirmations == list(range(tries))
    ap.close()
