"""The GUIDED-like controller flies the real rigid body where it is told."""

from __future__ import annotations

import math

import pytest

from sim_server.airframe import load_airframe
from sim_server.flight_controller import GuidedController
from sim_server.quadrotor import Quadrotor, RigidState
from sim_server.world import World


def fly(
    autopilot_hz: int,
    seconds: float,
    setpoint: tuple[float, float, float],
    yaw_rate: float = 0.0,
    command_until: float | None = None,
) -> list[tuple[float, RigidState]]:
    """Fly one quadrotor; the setpoint is resent at 10 Hz until ``command_until``."""
    airframe = load_airframe()
    world = World(240, autopilot_hz)
    world.build([])
    drone = Quadrotor(world.client, airframe, (0.0, 0.0, 20.0), 0.0)
    ctl = GuidedController(drone, airframe.guided, 3.0)
    dt = 1.0 / autopilot_hz
    per_setpoint = max(1, autopilot_hz // 10)
    trace = []
    t = 0.0
    try:
        for i in range(round(seconds * autopilot_hz)):
            if i % per_setpoint == 0 and (command_until is None or t < command_until):
                ctl.command(setpoint, yaw_rate, t)
            state = drone.read()
            drone.apply(ctl.update(state, dt, t), state, dt)
            world.step()
            t += dt
            trace.append((t, drone.read()))
    finally:
        world.close()
    return trace


@pytest.mark.parametrize("autopilot_hz", [60, 240])
def test_tracks_forward_velocity_setpoint(autopilot_hz: int) -> None:
    trace = fly(autopilot_hz, 6.0, (12.0, 0.0, 0.0))
    late = [s for t, s in trace if t > 4.0]
    assert all(abs(s.velocity[0] - 12.0) < 0.4 for s in late)
    assert all(abs(s.velocity[1]) < 0.2 and abs(s.velocity[2]) < 0.2 for s in late)
    assert all(abs(s.position[2] - 20.0) < 0.5 for _, s in trace), "holds altitude"


def test_acceleration_and_tilt_are_limited() -> None:
    gains = load_airframe().guided
    trace = fly(60, 4.0, (15.0, 0.0, 0.0))
    tilt = max(math.degrees(math.acos(min(1.0, s.rotation[8]))) for _, s in trace)
    assert tilt <= gains.max_tilt_deg + 1.0
    speed_at_1s = next(s.velocity[0] for t, s in trace if t >= 1.0)
    assert speed_at_1s <= gains.max_horizontal_accel_mps2 * 1.0 + 0.5


def test_climb_is_limited_to_the_configured_rate() -> None:
    trace = fly(60, 5.0, (0.0, 0.0, 8.0))
    assert max(s.velocity[2] for _, s in trace) <= 3.0 + 0.2
    assert trace[-1][1].velocity[2] > 2.7


def test_yaw_rate_setpoint() -> None:
    trace = fly(60, 4.0, (0.0, 0.0, 0.0), yaw_rate=math.radians(45.0))
    late = [s for t, s in trace if t > 2.0]
    assert all(abs(math.degrees(s.angular_velocity[2]) - 45.0) < 5.0 for s in late)


def test_hovers_after_the_guided_timeout() -> None:
    timeout = load_airframe().guided.guided_timeout_s
    trace = fly(60, 12.0, (8.0, 0.0, 0.0), command_until=1.0)
    before = [s for t, s in trace if t < timeout]
    assert max(s.velocity[0] for s in before) > 4.0, "it flew while setpoints were fresh"
    still_flying = next(s for t, s in trace if t >= timeout - 0.1)
    assert still_flying.velocity[0] > 4.0, "a setpoint stays in force until the timeout"
    after = [s for t, s in trace if t > timeout + 6.0]
    assert all(math.hypot(*s.velocity) < 0.3 for s in after), "braked to a hover"
    assert abs(trace[-1][1].position[2] - 20.0) < 1.0
