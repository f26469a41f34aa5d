"""The intruder's behaviours (paper §5.3): seeded reference paths it flies.

Each scenario is a *path*: given the time, the step length and where the chaser
is, it yields the reference position and velocity the intruder's own flight
controller then tracks (the intruder is a real quadrotor too, so it tilts,
lags and overshoots like one). Paths that steer (straight, zigzag, random, ...)
integrate a heading, a speed and a climb rate; paths with a closed form
(sinusoid, circle, occlusion slalom) evaluate it; ``custom`` interpolates the
user's timed waypoints; ``mixed`` chains paths on the paper's §6.5 schedule.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from shared_schemas.config import MIXED_SCHEDULE, EnvConfig, ScenarioName, Waypoint
from sim_server.flight_controller import wrap_angle
from sim_server.world import Building

Vec3 = tuple[float, float, float]

MIN_ALTITUDE_M = 5.0
MAX_ALTITUDE_M = 60.0


@dataclass(frozen=True, slots=True)
class Reference:
    """Where the intruder should be, and how fast it should move, at a time."""

    position: Vec3
    velocity: Vec3


class IntruderPath(ABC):
    """A reference path starting at ``origin`` with initial ``heading`` (rad)."""

    def __init__(self, origin: Vec3, heading: float, rng: np.random.Generator) -> None:
        self.origin = origin
        self.heading0 = heading
        self.rng = rng

    @abstractmethod
    def advance(self, t: float, dt: float, chaser: Vec3) -> Reference:
        """The reference at time ``t + dt`` (``t`` since this path started)."""

    @abstractmethod
    def start_reference(self) -> Reference:
        """The reference at t = 0, used to spawn the intruder already moving."""

    def buildings(self) -> list[Building]:
        """Obstacles this path is designed around (only ``occlusion`` has any)."""
        return []


class SteeredPath(IntruderPath):
    """A path integrated from a heading, a speed and a climb rate that ``steer`` sets."""

    turn_rate_dps = 45.0
    speed_accel_mps2 = 3.0

    def __init__(
        self, origin: Vec3, heading: float, rng: np.random.Generator, speed: float
    ) -> None:
        super().__init__(origin, heading, rng)
        self.position = origin
        self.heading = heading
        self.target_heading = heading
        self.speed = speed
        self.target_speed = speed
        self.climb = 0.0

    def start_reference(self) -> Reference:
        return Reference(self.position, self._velocity())

    def _velocity(self) -> Vec3:
        return (
            self.speed * math.cos(self.heading),
            self.speed * math.sin(self.heading),
            self.climb,
        )

    @abstractmethod
    def steer(self, t: float, chaser: Vec3) -> None:
        """Update ``target_heading``, ``target_speed`` and ``climb`` for time ``t``."""

    def advance(self, t: float, dt: float, chaser: Vec3) -> Reference:
        self.steer(t, chaser)
        max_turn = math.radians(self.turn_rate_dps) * dt
        turn = wrap_angle(self.target_heading - self.heading)
        self.heading = wrap_angle(self.heading + max(-max_turn, min(max_turn, turn)))
        max_dv = self.speed_accel_mps2 * dt
        self.speed += max(-max_dv, min(max_dv, self.target_speed - self.speed))
        x, y, z = self.position
        if z < MIN_ALTITUDE_M + 2.0:
            self.climb = max(self.climb, 0.5)
        elif z > MAX_ALTITUDE_M - 2.0:
            self.climb = min(self.climb, -0.5)
        vx, vy, vz = self._velocity()
        self.position = (x + vx * dt, y + vy * dt, z + vz * dt)
        return Reference(self.position, (vx, vy, vz))


class StraightPath(SteeredPath):
    """5 m/s with slight turns; breaks away sharply when the chaser comes close."""

    def __init__(
        self,
        origin: Vec3,
        heading: float,
        rng: np.random.Generator,
        speed: float = 5.0,
        evade_distance_m: float = 6.0,
        turn_deg: float = 15.0,
    ) -> None:
        super().__init__(origin, heading, rng, speed)
        self.evade_distance = evade_distance_m
        self.turn_deg = turn_deg
        self.next_turn = float(rng.uniform(3.0, 8.0))
        self.evading_until = -1.0
        self.evasions = 0

    def steer(self, t: float, chaser: Vec3) -> None:
        if t >= self.evading_until:
            self.climb = 0.0
            self.turn_rate_dps = 20.0
        close = math.dist(chaser, self.position) < self.evade_distance
        if self.evade_distance > 0 and close and t >= self.evading_until + 2.0:
            side = 1.0 if self.rng.random() < 0.5 else -1.0
            self.target_heading = wrap_angle(
                self.heading + side * math.radians(self.rng.uniform(60.0, 110.0))
            )
            self.climb = float(self.rng.uniform(-1.5, 1.5))
            self.turn_rate_dps = 90.0
            self.evading_until = t + 3.0
            self.evasions += 1
        elif t >= self.next_turn and t >= self.evading_until:
            self.target_heading = wrap_angle(
                self.heading0 + math.radians(self.rng.uniform(-self.turn_deg, self.turn_deg))
            )
            self.next_turn = t + float(self.rng.uniform(3.0, 8.0))


class ZigzagPath(SteeredPath):
    """Straight legs alternating 45 degrees either side of the base heading."""

    turn_rate_dps = 120.0

    def __init__(
        self, origin: Vec3, heading: float, rng: np.random.Generator, speed: float = 5.0
    ) -> None:
        super().__init__(origin, heading, rng, speed)
        self.leg_s = float(rng.uniform(4.0, 6.0))
        self.side = 1.0 if rng.random() < 0.5 else -1.0
        self.target_heading = wrap_angle(heading + self.side * math.radians(45.0))
        self.next_switch = self.leg_s / 2.0

    def steer(self, t: float, chaser: Vec3) -> None:
        if t >= self.next_switch:
            self.side = -self.side
            self.target_heading = wrap_angle(self.heading0 + self.side * math.radians(45.0))
            self.next_switch = t + self.leg_s


class RandomPath(SteeredPath):
    """Erratic: frequent large turns, sudden speed changes, climbs and dives."""

    turn_rate_dps = 75.0
    speed_accel_mps2 = 6.0

    def __init__(
        self,
        origin: Vec3,
        heading: float,
        rng: np.random.Generator,
        speed_range: tuple[float, float],
    ) -> None:
        super().__init__(origin, heading, rng, float(rng.uniform(*speed_range)))
        self.speed_range = speed_range
        self.next_change = float(rng.uniform(1.0, 3.0))
        self.changes = 0

    def steer(self, t: float, chaser: Vec3) -> None:
        if t >= self.next_change:
            self.target_heading = wrap_angle(
                self.heading + math.radians(self.rng.uniform(-120.0, 120.0))
            )
            self.target_speed = float(self.rng.uniform(*self.speed_range))
            self.climb = float(self.rng.uniform(-1.5, 1.5))
            self.next_change = t + float(self.rng.uniform(1.0, 3.0))
            self.changes += 1


class VaryingSpeedPath(StraightPath):
    """Straight-ish, the speed drifting pseudo-randomly over the range."""

    speed_accel_mps2 = 2.0

    def __init__(
        self,
        origin: Vec3,
        heading: float,
        rng: np.random.Generator,
        speed_range: tuple[float, float],
    ) -> None:
        super().__init__(origin, heading, rng, float(rng.uniform(*speed_range)), 0.0)
        self.speed_range = speed_range
        self.next_speed = float(rng.uniform(2.0, 5.0))

    def steer(self, t: float, chaser: Vec3) -> None:
        super().steer(t, chaser)
        if t >= self.next_speed:
            self.target_speed = float(self.rng.uniform(*self.speed_range))
            self.next_speed = t + float(self.rng.uniform(2.0, 5.0))


class ClosedFormPath(IntruderPath):
    """A path given by its offset (along, left, up) from the origin in the heading frame."""

    def __init__(
        self, origin: Vec3, heading: float, rng: np.random.Generator, speed: float
    ) -> None:
        super().__init__(origin, heading, rng)
        self.speed = speed

    @abstractmethod
    def offset(self, t: float) -> tuple[Vec3, Vec3]:
        """Position and velocity offsets at ``t``, in the start heading's frame."""

    def _world(self, t: float) -> Reference:
        (a, b, c), (va, vb, vc) = self.offset(t)
        ch, sh = math.cos(self.heading0), math.sin(self.heading0)
        ox, oy, oz = self.origin
        return Reference(
            (ox + ch * a - sh * b, oy + sh * a + ch * b, oz + c),
            (ch * va - sh * vb, sh * va + ch * vb, vc),
        )

    def start_reference(self) -> Reference:
        return self._world(0.0)

    def advance(self, t: float, dt: float, chaser: Vec3) -> Reference:
        return self._world(t + dt)


class SinusoidalPath(ClosedFormPath):
    """Paper §5.3: y(t) = 50 sin(2 pi / 60 * 3 t + phi) across a steady advance."""

    amplitude_m = 50.0
    cycles_per_minute = 3.0

    def __init__(
        self, origin: Vec3, heading: float, rng: np.random.Generator, speed: float = 5.0
    ) -> None:
        super().__init__(origin, heading, rng, speed)
        self.phase = float(rng.uniform(0.0, 2.0 * math.pi))
        self.omega = 2.0 * math.pi / 60.0 * self.cycles_per_minute

    def offset(self, t: float) -> tuple[Vec3, Vec3]:
        arg = self.omega * t + self.phase
        lateral = self.amplitude_m * (math.sin(arg) - math.sin(self.phase))
        lateral_v = self.amplitude_m * self.omega * math.cos(arg)
        return (self.speed * t, lateral, 0.0), (self.speed, lateral_v, 0.0)


class CircularPath(ClosedFormPath):
    """A steady circle of 25-50 m radius, either way round."""

    def __init__(
        self, origin: Vec3, heading: float, rng: np.random.Generator, speed: float
    ) -> None:
        super().__init__(origin, heading, rng, speed)
        self.radius = float(rng.uniform(25.0, 50.0))
        self.direction = 1.0 if rng.random() < 0.5 else -1.0

    def offset(self, t: float) -> tuple[Vec3, Vec3]:
        theta = self.speed * t / self.radius
        r, d = self.radius, self.direction
        position = (r * math.sin(theta), d * r * (1.0 - math.cos(theta)), 0.0)
        velocity = (self.speed * math.cos(theta), d * self.speed * math.sin(theta), 0.0)
        return position, velocity


class OcclusionPath(ClosedFormPath):
    """A slalom around tall buildings on the base line, so they hide the intruder."""

    period_m = 160.0
    sway_m = 14.0
    building_half_m = 4.0
    building_height_m = 45.0
    building_count = 6

    def __init__(
        self, origin: Vec3, heading: float, rng: np.random.Generator, speed: float = 6.0
    ) -> None:
        super().__init__(origin, heading, rng, speed)
        self.side = 1.0 if rng.random() < 0.5 else -1.0

    def offset(self, t: float) -> tuple[Vec3, Vec3]:
        s = self.speed * t
        k = 2.0 * math.pi / self.period_m
        lateral = self.side * self.sway_m * math.sin(k * s)
        lateral_v = self.side * self.sway_m * k * self.speed * math.cos(k * s)
        return (s, lateral, 0.0), (self.speed, lateral_v, 0.0)

    def buildings(self) -> list[Building]:
        """Buildings on the base line where the slalom swings widest around them."""
        ch, sh = math.cos(self.heading0), math.sin(self.heading0)
        out = []
        for i in range(self.building_count):
            along = self.period_m / 4.0 + i * self.period_m / 2.0
            out.append(
                Building(
                    self.origin[0] + ch * along,
                    self.origin[1] + sh * along,
                    self.building_half_m,
                    self.building_half_m,
                    self.building_height_m,
                )
            )
        return out


class WaypointPath(IntruderPath):
    """The user's timed waypoints, linearly interpolated; hovers after the last."""

    def __init__(self, waypoints: list[Waypoint], rng: np.random.Generator) -> None:
        first, second = waypoints[0], waypoints[1]
        heading = math.atan2(second.y - first.y, second.x - first.x)
        super().__init__((first.x, first.y, first.z), heading, rng)
        self.times = np.array([w.t for w in waypoints]) - waypoints[0].t
        self.points = np.array([[w.x, w.y, w.z] for w in waypoints])

    def _at(self, t: float) -> Reference:
        i = int(np.searchsorted(self.times, t, side="right")) - 1
        if i >= len(self.times) - 1:
            last = self.points[-1]
            return Reference((float(last[0]), float(last[1]), float(last[2])), (0.0, 0.0, 0.0))
        i = max(i, 0)
        span = self.times[i + 1] - self.times[i]
        frac = (t - self.times[i]) / span
        a, b = self.points[i], self.points[i + 1]
        pos = a + (b - a) * frac
        vel = (b - a) / span
        return Reference(
            (float(pos[0]), float(pos[1]), float(pos[2])),
            (float(vel[0]), float(vel[1]), float(vel[2])),
        )

    def start_reference(self) -> Reference:
        return self._at(0.0)

    def advance(self, t: float, dt: float, chaser: Vec3) -> Reference:
        return self._at(t + dt)


class MixedPath(IntruderPath):
    """The §6.5 track: each segment starts where and heading as the last one ended."""

    def __init__(
        self,
        origin: Vec3,
        heading: float,
        rng: np.random.Generator,
        dt: float,
        speed_range: tuple[float, float],
    ) -> None:
        super().__init__(origin, heading, rng)
        self.dt = dt
        self.speed_range = speed_range
        self.segment = 0
        self.segment_start = 0.0
        self.current = self._make(0, origin, heading)
        self._last = self.current.start_reference()

    def _make(self, index: int, origin: Vec3, heading: float) -> IntruderPath:
        name, speed, _ = MIXED_SCHEDULE[index]
        return make_path(name, origin, heading, self.rng, speed or None, self.speed_range)

    def segment_name(self) -> ScenarioName:
        return MIXED_SCHEDULE[self.segment][0]

    def start_reference(self) -> Reference:
        return self.current.start_reference()

    def advance(self, t: float, dt: float, chaser: Vec3) -> Reference:
        end_step = MIXED_SCHEDULE[self.segment][2]
        if t + dt > end_step * self.dt + 1e-9 and self.segment < len(MIXED_SCHEDULE) - 1:
            vx, vy, _ = self._last.velocity
            self.segment += 1
            self.segment_start = t
            self.current = self._make(self.segment, self._last.position, math.atan2(vy, vx))
        self._last = self.current.advance(t - self.segment_start, dt, chaser)
        return self._last


def make_path(
    name: ScenarioName,
    origin: Vec3,
    heading: float,
    rng: np.random.Generator,
    speed: float | None,
    speed_range: tuple[float, float],
) -> IntruderPath:
    """The path of one named behaviour; ``speed`` None uses the scenario's own."""
    match name:
        case ScenarioName.STRAIGHT:
            return StraightPath(origin, heading, rng, speed or 5.0)
        case ScenarioName.ZIGZAG:
            return ZigzagPath(origin, heading, rng, speed or 5.0)
        case ScenarioName.CIRCULAR:
            return CircularPath(origin, heading, rng, speed or float(rng.uniform(*speed_range)))
        case ScenarioName.SINUSOIDAL:
            return SinusoidalPath(origin, heading, rng, speed or 5.0)
        case ScenarioName.RANDOM:
            return RandomPath(origin, heading, rng, speed_range)
        case ScenarioName.HIGH_SPEED:
            return StraightPath(origin, heading, rng, speed or 10.0, evade_distance_m=0.0)
        case ScenarioName.VARYING_SPEED:
            return VaryingSpeedPath(origin, heading, rng, speed_range)
        case ScenarioName.OCCLUSION:
            return OcclusionPath(origin, heading, rng, speed or 6.0)
    raise ValueError(f"scenario {name} needs more than an origin (custom/mixed/any)")


def build_path(
    name: ScenarioName,
    config: EnvConfig,
    origin: Vec3,
    heading: float,
    rng: np.random.Generator,
    waypoints: list[Waypoint] | None,
    speed: float | None = None,
) -> IntruderPath:
    """The path for an episode of ``name`` (already resolved from ``any``).

    ``speed`` overrides the scenario's own (``any`` draws one per episode); the
    behaviours defined by a speed range (random, varying speed) keep their range.
    """
    speed_range = (config.intruder_min_speed_mps, config.intruder_max_speed_mps)
    if name is ScenarioName.CUSTOM:
        if waypoints is None:
            raise ValueError("scenario 'custom' needs waypoints")
        return WaypointPath(waypoints, rng)
    if name is ScenarioName.MIXED:
        return MixedPath(origin, heading, rng, config.dt, speed_range)
    return make_path(name, origin, heading, rng, speed, speed_range)
