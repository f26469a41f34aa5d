"""The sim's MAVLink vehicle endpoint, judged by real MAVLink bytes on loopback.

Each test flies a real ``ChaseEnv`` (PyBullet physics, the sim's flight controller)
behind a ``MavlinkVehicle`` whose clock runs 5x faster than the wall, so a 30 s
flight takes about 6 s. The ground station is plain pymavlink. Times are read off
the vehicle clock (time_boot_ms), so the checks do not depend on machine load.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import pytest
from mavlink_helpers import Ground, free_udp_port
from pymavlink import mavutil

from sim_server.copter import CopterParams
from sim_server.env import ChaseEnv
from sim_server.mavlink_link import LinkAddress, LinkError
from sim_server.mavlink_vehicle import (
    MavlinkVehicle,
    VehicleConfig,
    lone_env_holder,
    vehicle_env_config,
)

m = mavutil.mavlink
SPEEDUP = 5.0
ACCEPTED, DENIED, UNSUPPORTED, FAILED = 0, 2, 3, 4


@pytest.fixture
def env() -> Iterator[ChaseEnv]:
    e = ChaseEnv(vehicle_env_config(seed=11))
    yield e
    e.close()


@pytest.fixture
def udp(env: ChaseEnv) -> Iterator[tuple[Ground, MavlinkVehicle]]:
    """A vehicle sending to a ground station listening on a free loopback UDP port."""
    port = free_udp_port()
    ground = Ground(f"udpin:127.0.0.1:{port}")
    config = VehicleConfig(url=f"udpout:127.0.0.1:{port}", speedup=SPEEDUP)
    with MavlinkVehicle(lone_env_holder(env), config) as vehicle:
        ground.heartbeat()
        assert ground.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 50_000) == ACCEPTED
        assert ground.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 50_000) == ACCEPTED
        assert ground.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 200_000) == ACCEPTED
        yield ground, vehicle
    ground.close()


def heading_of(ground: Ground) -> float:
    return float(ground.until(lambda: ground.latest("ATTITUDE")).yaw)


def speed(p: object) -> float:
    return math.hypot(p.vx, p.vy)  # type: ignore[attr-defined]


def take_off(ground: Ground, altitude: float) -> None:
    assert ground.command(m.MAV_CMD_DO_SET_MODE, 1, 4) == ACCEPTED
    assert ground.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert ground.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude) == ACCEPTED
    ground.until(lambda: ground.latest("LOCAL_POSITION_NED").z < -(altitude - 0.3))


def test_full_guided_sequence(udp: tuple[Ground, MavlinkVehicle]) -> None:
    ground, vehicle = udp
    hb = ground.heartbeat()
    assert (hb.type, hb.autopilot) == (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert (hb.base_mode, hb.custom_mode) == (81, 0)  # STABILIZE, disarmed

    # Takeoff is refused before GUIDED + armed; setpoints on the ground do nothing.
    assert ground.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == FAILED
    assert ground.command(m.MAV_CMD_DO_SET_MODE, 1, 4) == ACCEPTED
    hb = ground.until(lambda: (h := ground.latest("HEARTBEAT")).custom_mode == 4 and h)
    assert hb.base_mode == 81 + 8
    assert ground.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == FAILED  # not armed
    assert ground.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    hb = ground.until(lambda: (h := ground.latest("HEARTBEAT")).base_mode & 128 and h)
    assert hb.base_mode == 81 + 8 + 128 and hb.system_status == m.MAV_STATE_ACTIVE
    ground.stream(0.5, lambda: ground.velocity(3, 0, 0))
    assert ground.position().z > -0.1, "a setpoint before takeoff moved the vehicle"

    # Takeoff to 5 m: the altitude is reached and the vehicle says it is in the air.
    assert ground.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == ACCEPTED
    p = ground.until(lambda: (q := ground.latest("LOCAL_POSITION_NED")).z < -4.7 and q, 15)
    assert p.z > -5.6
    ground.until(lambda: ground.latest("EXTENDED_SYS_STATE").landed_state == 2)  # IN_AIR

    # 1479 in BODY_OFFSET_NED, 2 m/s forward: the chaser flies along its heading.
    psi = heading_of(ground)
    start = ground.position()
    p = ground.stream(2.0, lambda: ground.velocity(2, 0, 0))
    along = (p.x - start.x) * math.cos(psi) + (p.y - start.y) * math.sin(psi)
    across = -(p.x - start.x) * math.sin(psi) + (p.y - start.y) * math.cos(psi)
    assert along > 2.0 and abs(across) < 0.3, (along, across)
    assert 1.7 < speed(p) < 2.3

    # The same stream stopped: the vehicle stops GUID_TIMEOUT (3 s) later, not before.
    ground.stream(1.0, lambda: ground.velocity(2, 0, 0))
    ground.velocity(2, 0, 0)
    t0 = ground.position().time_boot_ms
    stopped = ground.until(
        lambda: (q := ground.latest("LOCAL_POSITION_NED")) and speed(q) < 1.5 and q, 15
    )
    waited = (stopped.time_boot_ms - t0) / 1000.0
    assert 2.5 <= waited <= 3.5, waited
    ground.until(lambda: speed(ground.latest("LOCAL_POSITION_NED")) < 0.1)

    # A frame the vehicle does not fly (GLOBAL, 0), a NaN, a position mask: it holds.
    for frame, vx, mask in ((m.MAV_FRAME_GLOBAL, 3.0, 1479), (9, math.nan, 1479), (9, 3.0, 3576)):
        before = ground.position()
        after = ground.stream(1.0, lambda f=frame, v=vx, k=mask: ground.velocity(v, 0, 0, 0, f, k))
        moved = math.hypot(after.x - before.x, after.y - before.y)
        assert moved < 0.3 and speed(after) < 0.3, (frame, mask, moved)

    # LOCAL_NED: north stays north whatever the heading; yaw rate turns clockwise.
    p = ground.stream(1.5, lambda: ground.velocity(2, 0, 0, 0, m.MAV_FRAME_LOCAL_NED))
    assert p.vx > 1.5 and abs(p.vy) < 0.3, (p.vx, p.vy)
    psi0 = heading_of(ground)
    ground.stream(1.0, lambda: ground.velocity(0, 0, 0, 0.5))
    turned = (heading_of(ground) - psi0 + math.pi) % (2 * math.pi) - math.pi
    assert 0.25 < turned < 0.7, turned

    # Disarming in flight is refused; LAND descends, touches down and disarms.
    assert ground.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0) == DENIED
    assert ground.command(m.MAV_CMD_DO_SET_MODE, 1, 9) == ACCEPTED
    ground.until(lambda: ground.latest("HEARTBEAT").custom_mode == 9)
    ground.until(lambda: ground.latest("EXTENDED_SYS_STATE").landed_state == 4)  # LANDING
    hb = ground.until(lambda: not (h := ground.latest("HEARTBEAT")).base_mode & 128 and h, 20)
    assert hb.custom_mode == 9
    assert ground.position().z > -0.2
    ground.until(lambda: ground.latest("EXTENDED_SYS_STATE").landed_state == 1)  # ON_GROUND
    assert vehicle.status().chase_started and vehicle.error is None


def test_every_command_answered(udp: tuple[Ground, MavlinkVehicle]) -> None:
    ground, _ = udp
    assert ground.command(m.MAV_CMD_DO_SET_SERVO, 5, 1500) == UNSUPPORTED
    assert ground.command(m.MAV_CMD_NAV_RETURN_TO_LAUNCH) == UNSUPPORTED
    assert ground.command(m.MAV_CMD_DO_SET_MODE, 1, 3) == FAILED  # AUTO: not in the sim
    assert ground.command(m.MAV_CMD_DO_SET_MODE, 0, 4) == UNSUPPORTED  # no custom-mode flag
    assert ground.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, 147, 100_000) == UNSUPPORTED
    assert ground.command(m.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
    version = ground.until(lambda: ground.latest("AUTOPILOT_VERSION"))
    assert version.capabilities & m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED

    # The SET_MODE message is acknowledged as command 11, as ArduPilot does.
    ground.acks.clear()
    ground.mav.set_mode_send(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
    ack = ground.until(lambda: next((a for a in ground.acks if a.command == 11), None))
    assert ack.result == ACCEPTED
    ground.until(lambda: ground.latest("HEARTBEAT").custom_mode == 4)

    # COMMAND_INT reaches the same handlers.
    ground.acks.clear()
    ground.mav.command_int_send(1, 1, 0, m.MAV_CMD_DO_SET_MODE, 0, 0, 1, 5, 0, 0, 0, 0, 0)
    ack = ground.until(lambda: next((a for a in ground.acks if a.command == 176), None))
    assert ack.result == ACCEPTED
    ground.until(lambda: ground.latest("HEARTBEAT").custom_mode == 5)


def test_parameters(udp: tuple[Ground, MavlinkVehicle]) -> None:
    ground, vehicle = udp

    def param(name: str) -> float:
        ground.drain()
        ground.conn.messages.pop("PARAM_VALUE", None)
        ground.mav.param_request_read_send(1, 1, name.encode(), -1)
        return float(
            ground.until(
                lambda: (v := ground.latest("PARAM_VALUE")) is not None and v.param_id == name and v
            ).param_value
        )

    assert param("GUID_TIMEOUT") == 3.0
    ground.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 1.5, m.MAV_PARAM_TYPE_REAL32)
    ground.until(lambda: ground.latest("PARAM_VALUE").param_value == 1.5)
    assert vehicle.copter.params.GUID_TIMEOUT == 1.5
    ground.mav.param_set_send(1, 1, b"ANGLE_MAX", 4500, m.MAV_PARAM_TYPE_REAL32)  # read-only
    ground.mav.param_set_send(1, 1, b"LAND_SPEED", 9999, m.MAV_PARAM_TYPE_REAL32)  # too fast
    assert param("ANGLE_MAX") == 3500.0 and param("LAND_SPEED") == 50.0

    ground.drain()
    ground.seen.clear()
    ground.mav.param_request_list_send(1, 1)
    names = set(CopterParams().names())
    ground.until(
        lambda: {x.param_id for x in ground.seen if x.get_type() == "PARAM_VALUE"} == names
    )
    count = next(x for x in ground.seen if x.get_type() == "PARAM_VALUE").param_count
    assert count == len(names)


def test_message_interval_sets_the_rate(udp: tuple[Ground, MavlinkVehicle]) -> None:
    ground, _ = udp
    assert ground.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 200_000) == ACCEPTED  # 5 Hz
    ground.until(lambda: ground.latest("GLOBAL_POSITION_INT"))
    ground.seen.clear()
    ground.stream(3.0, lambda: None)
    # Judged on the vehicle's clock, not on what one drain happened to catch: a ground
    # station that lagged behind on a loaded machine also reads a backlog sent earlier.
    stamps = [x.time_boot_ms for x in ground.seen if x.get_type() == "GLOBAL_POSITION_INT"]
    gaps = sorted(b - a for a, b in itertools.pairwise(stamps))
    span_ms = stamps[-1] - stamps[0]
    assert span_ms >= 2600 and gaps[len(gaps) // 2] == 200, (span_ms, gaps)
    assert abs((len(stamps) - 1) - span_ms / 200) <= 1, (len(stamps), span_ms)  # none extra
    assert ground.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, 33, -1) == ACCEPTED  # off
    ground.seen.clear()
    ground.stream(1.0, lambda: None)
    assert not [x for x in ground.seen if x.get_type() == "GLOBAL_POSITION_INT"]


def test_tcpin_serves_clients_one_after_another(env: ChaseEnv) -> None:
    config = VehicleConfig(url="tcpin:127.0.0.1:0", speedup=SPEEDUP)
    with MavlinkVehicle(lone_env_holder(env), config) as vehicle:
        port = vehicle.link.bound_port
        for mode in (4, 5):
            ground = Ground(f"tcp:127.0.0.1:{port}")
            assert ground.heartbeat().autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert ground.command(m.MAV_CMD_DO_SET_MODE, 1, mode) == ACCEPTED
            ground.close()
        assert vehicle.status().custom_mode == 5


def test_link_strings_are_checked() -> None:
    assert LinkAddress.parse("udpout:127.0.0.1:14550").port == 14550
    for bad in ("udp:127.0.0.1:1", "tcpin:127.0.0.1", "udpout:127.0.0.1:0", "tcpin:h:x"):
        with pytest.raises(LinkError):
            LinkAddress.parse(bad)
