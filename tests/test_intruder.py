"""Each intruder behaviour has the shape paper §5.3 gives it, and is seeded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared_schemas.config import TRAINING_SCENARIOS, EnvConfig, ScenarioName, Waypoint
from sim_server.intruder import (
    MIXED_SCHEDULE,
    CircularPath,
    MixedPath,
    RandomPath,
    Reference,
    SinusoidalPath,
    StraightPath,
    build_path,
)

DT = 0.1
ORIGIN = (0.0, 0.0, 20.0)
FAR = (1e4, 1e4, 20.0)


def run(path: object, seconds: float, chaser: tuple[float, float, float] = FAR) -> list[Reference]:
    refs = []
    for i in range(round(seconds / DT)):
        refs.append(path.advance(i * DT, DT, chaser))  # type: ignore[attr-defined]
    return refs


def path_of(name: ScenarioName, seed: int = 0, heading: float = 0.3) -> object:
    return build_path(name, EnvConfig(), ORIGIN, heading, np.random.default_rng(seed), None)


def speeds(refs: list[Reference]) -> np.ndarray:
    return np.array([math.hypot(r.velocity[0], r.velocity[1]) for r in refs])


def headings(refs: list[Reference]) -> np.ndarray:
    return np.array([math.atan2(r.velocity[1], r.velocity[0]) for r in refs])


def test_sinusoid_has_50_m_amplitude_and_three_cycles_a_minute() -> None:
    path = SinusoidalPath(ORIGIN, 0.0, np.random.default_rng(1))
    refs = run(path, 60.0)
    lateral = np.array([r.position[1] for r in refs])
    assert (lateral.max() - lateral.min()) / 2.0 == pytest.approx(50.0, abs=0.5)
    vy = np.array([r.velocity[1] for r in refs])
    sign_changes = int(np.sum(np.diff(np.sign(vy)) != 0))
    assert sign_changes == 6, "3 oscillations = 6 turning points a minute"
    assert all(r.velocity[0] == pytest.approx(5.0) for r in refs)


def test_circle_keeps_its_radius() -> None:
    path = CircularPath(ORIGIN, 0.0, np.random.default_rng(2), speed=7.0)
    refs = run(path, 90.0)
    centre = np.array([0.0, path.direction * path.radius])
    radii = [np.linalg.norm(np.array(r.position[:2]) - centre) for r in refs]
    assert np.ptp(radii) < 1e-6
    assert 25.0 <= path.radius <= 50.0
    assert speeds(refs) == pytest.approx(np.full(len(refs), 7.0))


def test_zigzag_alternates_45_degrees_either_side() -> None:
    refs = run(path_of(ScenarioName.ZIGZAG, heading=0.0), 60.0)
    h = np.degrees(headings(refs))
    assert np.mean(np.abs(np.abs(h) - 45.0) < 3.0) > 0.8, "mostly on the two legs"
    assert np.sum(h > 40) > 100 and np.sum(h < -40) > 100
    legs = int(np.sum(np.diff(np.sign(h)) != 0))
    assert legs >= 10
    assert speeds(refs) == pytest.approx(np.full(len(refs), 5.0))


def test_straight_turns_slightly_and_evades_a_close_chaser() -> None:
    path = StraightPath(ORIGIN, 0.0, np.random.default_rng(3))
    refs = run(path, 60.0)
    assert np.max(np.abs(np.degrees(headings(refs)))) <= 15.0 + 1e-6
    assert speeds(refs) == pytest.approx(np.full(len(refs), 5.0))
    chased = StraightPath(ORIGIN, 0.0, np.random.default_rng(3))
    refs = []
    for i in range(100):
        here = chased.position
        refs.append(chased.advance(i * DT, DT, (here[0] - 3.0, here[1], here[2])))
    assert chased.evasions >= 1
    assert np.max(np.abs(np.degrees(headings(refs)))) > 45.0, "a sharp break-away"


def test_random_changes_course_and_speed_often() -> None:
    path = RandomPath(ORIGIN, 0.0, np.random.default_rng(4), (5.0, 10.0))
    refs = run(path, 60.0)
    assert path.changes >= 20
    s = speeds(refs)
    assert s.min() >= 5.0 - 1e-9 and s.max() <= 10.0 + 1e-9 and np.ptp(s) > 3.0
    assert np.ptp([r.position[2] for r in refs]) > 2.0, "climbs and dives"


def test_high_speed_is_10_mps_and_varying_speed_spans_the_range() -> None:
    fast = run(path_of(ScenarioName.HIGH_SPEED), 30.0)
    assert speeds(fast) == pytest.approx(np.full(len(fast), 10.0))
    varying = speeds(run(path_of(ScenarioName.VARYING_SPEED, seed=5), 120.0))
    assert varying.min() >= 5.0 - 1e-9 and varying.max() <= 10.0 + 1e-9
    assert np.ptp(varying) > 3.0


def test_occlusion_path_slaloms_clear_of_its_buildings() -> None:
    path = path_of(ScenarioName.OCCLUSION, heading=0.0)
    buildings = path.buildings()  # type: ignore[attr-defined]
    assert len(buildings) >= 4
    refs = run(path, 150.0)
    for b in buildings:
        gap = min(
            max(abs(r.position[0] - b.x) - b.half_x, abs(r.position[1] - b.y) - b.half_y)
            for r in refs
        )
        assert gap > 5.0, "the intruder flies around, never through"
        assert b.height > ORIGIN[2]


def test_custom_waypoints_are_interpolated_and_held() -> None:
    waypoints = [
        Waypoint(t=0, x=0, y=0, z=10),
        Waypoint(t=10, x=50, y=0, z=10),
        Waypoint(t=20, x=50, y=40, z=15),
    ]
    path = build_path(
        ScenarioName.CUSTOM, EnvConfig(), ORIGIN, 0.0, np.random.default_rng(0), waypoints
    )
    refs = run(path, 25.0)
    at = {round((i + 1) * DT, 1): r for i, r in enumerate(refs)}
    assert at[5.0].position == pytest.approx((25.0, 0.0, 10.0))
    assert at[10.0].position == pytest.approx((50.0, 0.0, 10.0))
    assert at[15.0].position == pytest.approx((50.0, 20.0, 12.5))
    assert at[15.0].velocity == pytest.approx((0.0, 4.0, 0.5))
    assert at[24.0].position == pytest.approx((50.0, 40.0, 15.0))
    assert at[24.0].velocity == (0.0, 0.0, 0.0)


def test_mixed_track_follows_the_paper_schedule_without_jumps() -> None:
    path = MixedPath(ORIGIN, 0.0, np.random.default_rng(6), DT, (5.0, 10.0))
    names = []
    last = None
    for step in range(17500):
        ref = path.advance(step * DT, DT, FAR)
        names.append(path.segment_name())
        if last is not None:
            assert math.dist(ref.position, last) < 25.0 * DT, f"jump at step {step}"
        last = ref.position
    for name, _, end in MIXED_SCHEDULE:
        assert names[end - 1] is name
    assert names[1999] is ScenarioName.STRAIGHT and names[2000] is ScenarioName.ZIGZAG


@pytest.mark.parametrize("name", TRAINING_SCENARIOS)
def test_every_behaviour_is_seeded(name: ScenarioName) -> None:
    first = [r.position for r in run(path_of(name, seed=11), 30.0)]
    again = [r.position for r in run(path_of(name, seed=11), 30.0)]
    assert first == again
    if name not in (ScenarioName.OCCLUSION,):
        other = [r.position for r in run(path_of(name, seed=12), 30.0)]
        assert other != first
