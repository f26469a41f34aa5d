"""The chase environment: world, two quadrotors, intruder path, camera, reward.

This is the env core: no HTTP in it. ``ChaseEnv`` is a ``gymnasium.Env``
(registered as ``chaser/Chase-v0``) whose observation is the stack of the last
``history`` observations (paper §4.2), and it also speaks the wire models of
``shared_schemas`` so the Flask app stays a thin shell over it.

One step: the policy's [-1, 1]^4 is scaled to a velocity + yaw-rate setpoint,
each velocity component moves at most ``max_setpoint_change_mps`` from the last
setpoint (the paper's (-2, 2) m/s clip), the heading-frame velocity is turned
into the world frame with the current heading (as ArduCopter does on receipt
of a BODY_OFFSET_NED setpoint), both autopilots fly ``dt`` of physics, then
the camera looks, the reward is scored and the episode may end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from shared_schemas.config import (
    TRAINING_SCENARIOS,
    EnvConfig,
    ScenarioName,
    Waypoint,
    check_waypoints,
)
from shared_schemas.sim import (
    ACTION_SIZE,
    OBSERVATION_SIZE,
    BatchStepResult,
    Box,
    Observation,
    Pose,
    ResetResponse,
    RewardTerms,
    Setpoint,
    SpaceSpec,
    StepInfo,
    StepResult,
)
from sim_server.airframe import load_airframe
from sim_server.camera import PinholeCamera, PixelBox
from sim_server.errors import DetectorUnavailable, EpisodeOver, InvalidConfig
from sim_server.flight_controller import GuidedController, wrap_angle
from sim_server.intruder import IntruderPath, MixedPath, Reference, build_path
from sim_server.observation import Observed, make_observer
from sim_server.quadrotor import Quadrotor, RigidState, Vec3, hull_points
from sim_server.reward import Reward
from sim_server.textures import scenery_bank
from sim_server.world import BUILDING_RGBA, GROUND_RGBA, Building, World, random_buildings

VELOCITY_BOUND_MPS = 50.0
INTRUDER_POSITION_GAIN = 1.0
INTRUDER_YAW_GAIN = 2.0
INTRUDER_MAX_SPEED_MPS = 25.0
INTRUDER_MAX_CLIMB_MPS = 5.0
SIGHT_HEIGHT_M = 0.035
"""Height of the motor points the occlusion rays aim at, body frame."""
NOISE_STREAM = 0x6E6F6973
"""Seed-sequence key of the observation-noise generator, apart from the episode's own."""
SPAWN_FLOOR_M = 2.0
"""The intruder's lowest altitude at spawn: a spawn elevation under the chaser goes no
deeper than this."""


def observation_bounds(history: int) -> tuple[np.ndarray, np.ndarray]:
    """Low and high of the (history, 8) state: box in [0, 1], m/s, rad."""
    v, pi = VELOCITY_BOUND_MPS, math.pi
    low = np.array([0, 0, 0, 0, -v, -v, -v, -pi], dtype=np.float32)
    high = np.array([1, 1, 1, 1, v, v, v, pi], dtype=np.float32)
    return np.tile(low, (history, 1)), np.tile(high, (history, 1))


@dataclass(slots=True)
class StepOutcome:
    """What one reset or step produced, before it is shaped for gym or the wire."""

    observation: list[float]
    visible: bool
    occluded: bool
    box_px: PixelBox | None
    drone_box_px: PixelBox | None
    """The box of the intruder's own pixels in the rendered frame (what the detector is
    trained to box; the hull's ``box_px`` is up to a pixel wider): detector mode only,
    None when no frame was rendered or the intruder is not visible."""
    observed: Observed
    terms: RewardTerms
    terminated: bool
    truncated: bool
    distance_m: float
    trajectory_error_m: float
    too_close: bool
    collided: bool
    chaser: RigidState
    intruder: RigidState


class PathMemory:
    """The intruder's flown path, for the distance from the chaser to it."""

    def __init__(self, capacity: int = 2048) -> None:
        self._starts = np.zeros((capacity, 3))
        self._deltas = np.zeros((capacity, 3))
        self._lengths2 = np.zeros(capacity)
        self._count = 0
        self._last: np.ndarray | None = None

    def add(self, point: Vec3) -> None:
        here = np.array(point)
        if self._last is not None:
            if self._count == len(self._starts):
                grow = len(self._starts)
                self._starts = np.concatenate([self._starts, np.zeros((grow, 3))])
                self._deltas = np.concatenate([self._deltas, np.zeros((grow, 3))])
                self._lengths2 = np.concatenate([self._lengths2, np.zeros(grow)])
            delta = here - self._last
            self._starts[self._count] = self._last
            self._deltas[self._count] = delta
            self._lengths2[self._count] = max(float(delta @ delta), 1e-12)
            self._count += 1
        self._last = here

    def distance(self, point: Vec3) -> float:
        """Distance from ``point`` to the nearest point of the path so far."""
        c = np.array(point)
        if self._count == 0:
            return float(np.linalg.norm(c - self._last)) if self._last is not None else 0.0
        n = self._count
        rel = c - self._starts[:n]
        frac = np.clip(np.einsum("ij,ij->i", rel, self._deltas[:n]) / self._lengths2[:n], 0, 1)
        nearest = rel - frac[:, None] * self._deltas[:n]
        return float(np.sqrt(np.einsum("ij,ij->i", nearest, nearest).min()))


class ChaseEnv(gym.Env[np.ndarray, np.ndarray]):
    """A chaser quadrotor keeping an intruder quadrotor centred in its camera."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012

    def __init__(
        self,
        config: EnvConfig | dict[str, Any] | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise InvalidConfig(f"render_mode {render_mode!r}: only 'rgb_array' is supported")
        if config is None:
            config = EnvConfig()
        elif isinstance(config, dict):
            config = EnvConfig.model_validate(config)
        self.config: EnvConfig = config
        self.render_mode = render_mode
        self.airframe = load_airframe()
        self.world = World(config.physics_hz, config.autopilot_hz, config.camera.renderer)
        self.camera = PinholeCamera(config.camera, self.airframe.camera_mount_m)
        self.reward = Reward(config.reward, config.camera.width, config.camera.height)
        self.observer = make_observer(
            config.observation_mode,
            config.oracle_noise,
            config.detector,
            config.camera.width,
            config.camera.height,
        )
        self._noise_rng = np.random.default_rng(
            None if config.seed is None else [config.seed, NOISE_STREAM]
        )
        self._action_box = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_SIZE,), dtype=np.float32)
        low, high = observation_bounds(config.history)
        self._state_box = gym.spaces.Box(low, high, dtype=np.float32)
        self.action_space = self._action_box
        self.observation_space = self._state_box
        a = config.action
        self._action_scale = (
            a.max_forward_mps,
            a.max_lateral_mps,
            a.max_vertical_mps,
            math.radians(a.max_yaw_rate_dps),
        )
        self._autopilot_dt = 1.0 / config.autopilot_hz
        self._sight_points: list[Vec3] = [
            (x, y, SIGHT_HEIGHT_M) for x, y in self.airframe.motor_positions_m
        ]
        self.episode = 0
        self.step_count = 0
        self.time_s = 0.0
        self.scenario: ScenarioName = config.scenario
        self._seeded = False
        self._done = True
        self._outcome: StepOutcome | None = None
        self._history = np.zeros((config.history, OBSERVATION_SIZE), dtype=np.float32)
        self._setpoint = [0.0, 0.0, 0.0, 0.0]
        self._steps_lost = 0

    # ---- episode set-up -------------------------------------------------------------

    def _spawn(
        self,
        rng: np.random.Generator,
        scenario: ScenarioName,
        waypoints: list[Waypoint] | None,
        speed: float | None = None,
    ) -> tuple[Vec3, float, IntruderPath]:
        """Chaser pose and the intruder's path, the intruder in view at t = 0."""
        s = self.config.spawn
        if scenario is ScenarioName.CUSTOM:
            path = build_path(scenario, self.config, (0.0, 0.0, 0.0), 0.0, rng, waypoints)
            ox, oy, oz = path.origin
            back = float(rng.uniform(s.min_distance_m, s.max_distance_m))
            h = path.heading0
            return (ox - back * math.cos(h), oy - back * math.sin(h), oz), h, path
        altitude = float(rng.uniform(s.min_altitude_m, s.max_altitude_m))
        yaw = float(rng.uniform(-math.pi, math.pi))
        distance = float(rng.uniform(s.min_distance_m, s.max_distance_m))
        bearing = yaw + math.radians(float(rng.uniform(-s.max_bearing_deg, s.max_bearing_deg)))
        elevation = math.radians(float(rng.uniform(*self._elevation_range(altitude, distance))))
        origin = (
            distance * math.cos(elevation) * math.cos(bearing),
            distance * math.cos(elevation) * math.sin(bearing),
            altitude + distance * math.sin(elevation),
        )
        heading = yaw + math.radians(float(rng.uniform(-30.0, 30.0)))
        path = build_path(scenario, self.config, origin, heading, rng, waypoints, speed)
        return (0.0, 0.0, altitude), yaw, path

    def _elevation_range(self, altitude: float, distance: float) -> tuple[float, float]:
        """The spawn's elevation range in degrees, clipped to where the intruder can be
        seen (5 deg inside the vertical FOV) and above the ground (``SPAWN_FLOOR_M``)."""
        s = self.config.spawn
        edge = self.camera.vfov_deg / 2.0 - 5.0
        drop = (SPAWN_FLOOR_M - altitude) / distance
        floor = math.degrees(math.asin(max(-1.0, min(1.0, drop))))
        low = min(max(s.min_elevation_deg, -edge, floor), edge)
        high = min(max(s.max_elevation_deg, low), edge)
        return low, high

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode. ``options``: ``scenario`` and ``waypoints`` for this episode."""
        options = options or {}
        scenario = ScenarioName(options.get("scenario") or self.config.scenario)
        waypoints = options.get("waypoints") or self.config.waypoints
        if scenario is ScenarioName.CUSTOM:
            # Checked before anything changes, so a refused reset leaves the episode as it was.
            if not waypoints:
                raise InvalidConfig("waypoints: scenario 'custom' needs waypoints")
            try:
                check_waypoints(waypoints)
            except ValueError as exc:
                raise InvalidConfig(f"waypoints: {exc}") from exc
        if seed is None and not self._seeded:
            seed = self.config.seed
        super().reset(seed=seed)
        self._seeded = True
        if seed is not None:
            self._noise_rng = np.random.default_rng([seed, NOISE_STREAM])
        rng = self.np_random
        speed = None
        if scenario is ScenarioName.ANY:
            # Paper §5.1: a random behaviour per episode, at a speed that "varies from
            # episode to episode, ranging between 5 m/s and 10 m/s".
            scenario = TRAINING_SCENARIOS[int(rng.integers(len(TRAINING_SCENARIOS)))]
            lo, hi = self.config.intruder_min_speed_mps, self.config.intruder_max_speed_mps
            speed = float(rng.uniform(lo, hi))
        self.scenario = scenario
        chaser_pos, chaser_yaw, self.path = self._spawn(rng, scenario, waypoints, speed)
        start: Reference = self.path.start_reference()
        buildings: list[Building] = self.path.buildings() + random_buildings(
            rng, self.config.buildings, chaser_pos[:2], [chaser_pos, start.position]
        )
        self.world.build(buildings)
        c = self.world.client
        af = self.airframe
        limits = self.config.action
        self.chaser = Quadrotor(c, af, chaser_pos, chaser_yaw)
        self.intruder = Quadrotor(
            c, af, start.position, math.atan2(start.velocity[1], start.velocity[0]), start.velocity
        )
        for vehicle in (self.chaser, self.intruder):
            vehicle.wind = self.config.wind_mps
        self._random_buildings = self.world.buildings[len(self.path.buildings()) :]
        # The intruder's paths do not plan around random buildings: let it pass them.
        self.world.ignore_collisions(self.intruder.body, self._random_buildings)
        if self.config.scenery == "textured":
            # A child stream: the episode's other draws are those of a plain episode.
            walls = [BUILDING_RGBA[:3]] * len(self.world.buildings)
            scenery_bank().texture_world(
                self.world, rng.spawn(1)[0], chaser_pos[:2], GROUND_RGBA[:3], walls
            )
        self.chaser_ctl = GuidedController(self.chaser, af.guided, limits.max_vertical_mps)
        self.intruder_ctl = GuidedController(self.intruder, af.guided, INTRUDER_MAX_CLIMB_MPS)
        self.intruder_ctl.reset_target(start.velocity, self.intruder.read().yaw)
        self._hull = hull_points(c, self.intruder.body)
        self._path_memory = PathMemory()
        self._setpoint = [0.0, 0.0, 0.0, 0.0]
        self._steps_lost = 0
        self.episode += 1
        self.step_count = 0
        self.time_s = 0.0
        self._done = False
        self.observer.reset()
        outcome = self._observe()
        self._history[:] = np.asarray(outcome.observation, dtype=np.float32)
        self._outcome = outcome
        return self._history.copy(), self._gym_info(outcome)

    # ---- stepping -----------------------------------------------------------------------

    def step(
        self, action: np.ndarray | list[float]
    ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        outcome = self.advance(action)
        return (
            self._history.copy(),
            outcome.terms.total,
            outcome.terminated,
            outcome.truncated,
            self._gym_info(outcome),
        )

    def advance(self, action: np.ndarray | list[float]) -> StepOutcome:
        """One control step; the core of ``step`` and of the server's step endpoints."""
        if self._done:
            raise EpisodeOver(
                "the episode is over: reset the env" if self.episode else "reset the env first"
            )
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_SIZE,) or not np.isfinite(a).all():
            raise InvalidConfig(f"action must be {ACTION_SIZE} finite numbers, got {a.tolist()}")
        a = np.clip(a, -1.0, 1.0)
        limit = self.config.action.max_setpoint_change_mps
        sp = self._setpoint
        for i in range(3):
            target = float(a[i]) * self._action_scale[i]
            sp[i] += max(-limit, min(limit, target - sp[i]))
        sp[3] = float(a[3]) * self._action_scale[3]

        chaser = self.chaser.read()
        cy, sy = math.cos(chaser.yaw), math.sin(chaser.yaw)
        world_v = (cy * sp[0] - sy * sp[1], sy * sp[0] + cy * sp[1], sp[2])
        self.chaser_ctl.command(world_v, sp[3], self.time_s)
        ref = self.path.advance(self.time_s, self.config.dt, chaser.position)
        self._command_intruder(ref)

        dt = self._autopilot_dt
        now = self.time_s
        for _ in range(self.config.autopilot_updates):
            for vehicle, ctl in (
                (self.chaser, self.chaser_ctl),
                (self.intruder, self.intruder_ctl),
            ):
                state = vehicle.read()
                vehicle.apply(ctl.update(state, dt, now), state, dt)
            self.world.step()
            now += dt
        self.step_count += 1
        self.time_s = self.step_count * self.config.dt

        outcome = self._observe()
        outcome.truncated = not outcome.terminated and self.step_count >= self.config.max_steps
        self._done = outcome.terminated or outcome.truncated
        self._history[:-1] = self._history[1:]
        self._history[-1] = np.asarray(outcome.observation, dtype=np.float32)
        self._outcome = outcome
        return outcome

    def _command_intruder(self, ref: Reference) -> None:
        """Track the path's reference: velocity feed-forward plus position error."""
        state = self.intruder.read()
        k = INTRUDER_POSITION_GAIN
        v = [ref.velocity[i] + k * (ref.position[i] - state.position[i]) for i in range(3)]
        speed = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
        if speed > INTRUDER_MAX_SPEED_MPS:
            v = [x * INTRUDER_MAX_SPEED_MPS / speed for x in v]
        yaw_rate = 0.0
        if math.hypot(ref.velocity[0], ref.velocity[1]) > 0.5:
            facing = math.atan2(ref.velocity[1], ref.velocity[0])
            yaw_rate = max(-1.5, min(1.5, INTRUDER_YAW_GAIN * wrap_angle(facing - state.yaw)))
        self.intruder_ctl.command((v[0], v[1], v[2]), yaw_rate, self.time_s)

    def _observe(self) -> StepOutcome:
        """Look, score and record; also extends the intruder's flown path by where it is."""
        chaser = self.chaser.read()
        intruder = self.intruder.read()
        self._path_memory.add(intruder.position)
        pose = self.camera.pose(chaser)
        box = self.camera.project_hull(pose, self._hull, intruder)
        occluded = False
        if box is not None:
            sight = [intruder.position] + [
                self._world_point(intruder, m) for m in self._sight_points
            ]
            if not self.camera.line_of_sight(self.world.client, pose, self.intruder.body, sight):
                occluded = True
                box = None
        visible = box is not None
        self._steps_lost = 0 if visible else self._steps_lost + 1
        distance = math.dist(chaser.position, intruder.position)
        frame, drone_box = None, None
        if self.observer.needs_frame:
            # The drone's own box scores the detector on its own labels.
            frame, drawn = self.camera.render_with_box(self.world.client, pose, self.intruder.body)
            drone_box = drawn if visible else None
        try:
            observed = self.observer.observe(box, distance, frame, self._noise_rng)
        except DetectorUnavailable:
            self._done = True  # the physics has moved on without an observation
            raise
        too_close = distance < self.config.reward.safety_distance_m
        lost_limit_hit = not visible and self._steps_lost >= self.config.lost_limit
        terms = self.reward.terms(box, too_close, lost_limit_hit)
        yaw = chaser.yaw
        cy, sy = math.cos(yaw), math.sin(yaw)
        vx, vy, vz = chaser.velocity
        bound = VELOCITY_BOUND_MPS

        def clip(x: float) -> float:
            return max(-bound, min(bound, x))

        seen = observed.box_px
        if seen is None:
            norm_box = [0.0, 0.0, 0.0, 0.0]
        else:
            w, h = self.camera.width, self.camera.height
            norm_box = [seen[0] / w, seen[1] / h, seen[2] / w, seen[3] / h]
        observation = [*norm_box, clip(cy * vx + sy * vy), clip(-sy * vx + cy * vy), clip(vz), yaw]
        return StepOutcome(
            observation=observation,
            visible=visible,
            occluded=occluded,
            box_px=box,
            drone_box_px=drone_box,
            observed=observed,
            terms=terms,
            terminated=lost_limit_hit,
            truncated=False,
            distance_m=distance,
            trajectory_error_m=self._path_memory.distance(chaser.position),
            too_close=too_close,
            collided=self.world.touching(self.chaser.body),
            chaser=chaser,
            intruder=intruder,
        )

    @staticmethod
    def _world_point(state: RigidState, local: Vec3) -> Vec3:
        r = state.rotation
        px, py, pz = state.position
        x, y, z = local
        return (
            px + r[0] * x + r[1] * y + r[2] * z,
            py + r[3] * x + r[4] * y + r[5] * z,
            pz + r[6] * x + r[7] * y + r[8] * z,
        )

    # ---- views --------------------------------------------------------------------------

    def _gym_info(self, o: StepOutcome) -> dict[str, Any]:
        return {
            "step": self.step_count,
            "scenario": self.scenario.value,
            "visible": o.visible,
            "occluded": o.occluded,
            "steps_lost": self._steps_lost,
            "true_box_px": o.box_px,
            "drone_box_px": o.drone_box_px,
            "observed_box_px": o.observed.box_px,
            "detection_confidence": o.observed.confidence,
            "detector_latency_ms": o.observed.latency_ms,
            "distance_m": o.distance_m,
            "trajectory_error_m": o.trajectory_error_m,
            "too_close": o.too_close,
            "collided": o.collided,
            "reward_terms": {
                "track": o.terms.track,
                "align": o.terms.align,
                "penalty": o.terms.penalty,
            },
        }

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.frame()

    def _render(self, segmentation: bool) -> tuple[np.ndarray, np.ndarray | None]:
        if self._outcome is None:
            raise EpisodeOver("reset the env first")
        pose = self.camera.pose(self.chaser.read())
        return self.camera.render(self.world.client, pose, segmentation=segmentation)

    def frame(self) -> np.ndarray:
        """The chaser's camera image now (H x W x 3 RGB)."""
        return self._render(segmentation=False)[0]

    def segmentation(self) -> np.ndarray:
        """Body ids per pixel of the current camera image (for tests and datasets)."""
        mask = self._render(segmentation=True)[1]
        assert mask is not None
        return mask

    @property
    def needs_reset(self) -> bool:
        """True before the first reset and after an episode ended."""
        return self._done

    @property
    def true_box_px(self) -> PixelBox | None:
        return self._outcome.box_px if self._outcome else None

    @property
    def observed_box_px(self) -> PixelBox | None:
        return self._outcome.observed.box_px if self._outcome else None

    def end_episode(self) -> None:
        """End the episode now (a batch the client never saw the results of)."""
        self._done = True

    @property
    def segment(self) -> ScenarioName:
        """The behaviour flying now (the current segment on the mixed track)."""
        if isinstance(self.path, MixedPath):
            return self.path.segment_name()
        return self.scenario

    def close(self) -> None:
        self.world.close()

    # ---- the wire --------------------------------------------------------------------

    def spaces(self) -> tuple[SpaceSpec, SpaceSpec]:
        obs = self._state_box
        act = self._action_box
        return (
            SpaceSpec(
                shape=list(obs.shape),
                low=obs.low.reshape(-1).tolist(),
                high=obs.high.reshape(-1).tolist(),
            ),
            SpaceSpec(shape=list(act.shape), low=act.low.tolist(), high=act.high.tolist()),
        )

    def reset_wire(
        self,
        seed: int | None,
        scenario: ScenarioName | None,
        waypoints: list[Waypoint] | None,
    ) -> ResetResponse:
        self.reset(seed=seed, options={"scenario": scenario, "waypoints": waypoints})
        assert self._outcome is not None
        o = self._outcome
        return ResetResponse.model_construct(
            observation=wire_observation(o),
            state=self._history.tolist(),
            info=self._wire_info(o),
        )

    def step_wire(self, action: list[float]) -> StepResult:
        return StepResult.model_construct(**self._step_fields(action))

    def batch_step_wire(self, env_id: str, action: list[float]) -> BatchStepResult:
        """``step_wire`` as one row of a batch answer (built once, not copied per env)."""
        return BatchStepResult.model_construct(env_id=env_id, **self._step_fields(action))

    def _step_fields(self, action: list[float]) -> dict[str, Any]:
        o = self.advance(action)
        return {
            "observation": wire_observation(o),
            "state": self._history.tolist(),
            "reward": o.terms.total,
            "reward_terms": o.terms,
            "terminated": o.terminated,
            "truncated": o.truncated,
            "info": self._wire_info(o),
        }

    def _normalised(self, box: PixelBox | None) -> Box | None:
        if box is None:
            return None
        w, h = self.camera.width, self.camera.height
        x0, y0, x1, y1 = box
        return Box.model_construct(x_low=x0 / w, y_low=y0 / h, x_high=x1 / w, y_high=y1 / h)

    def _wire_info(self, o: StepOutcome) -> StepInfo:
        sp = self._setpoint
        return StepInfo.model_construct(
            step=self.step_count,
            episode=self.episode,
            time_s=self.time_s,
            scenario=self.scenario,
            true_box=self._normalised(o.box_px),
            drone_box=self._normalised(o.drone_box_px),
            observed_box=self._normalised(o.observed.box_px),
            detection_confidence=o.observed.confidence,
            detector_latency_ms=o.observed.latency_ms,
            visible=o.visible,
            occluded=o.occluded,
            steps_lost=self._steps_lost,
            distance_m=o.distance_m,
            trajectory_error_m=o.trajectory_error_m,
            too_close=o.too_close,
            collided=o.collided,
            setpoint=Setpoint.model_construct(
                forward_mps=sp[0],
                lateral_mps=sp[1],
                vertical_mps=sp[2],
                yaw_rate_dps=math.degrees(sp[3]),
            ),
            chaser=_pose(o.chaser),
            intruder=_pose(o.intruder),
        )


def first_frame(
    width: int, height: int, seed: int, scenario: ScenarioName = ScenarioName.STRAIGHT
) -> np.ndarray:
    """The chaser's camera image right after a seeded reset, the intruder in view: a
    real frame to time or test a detector on without a server."""
    config = EnvConfig.model_validate(
        {"camera": {"width": width, "height": height}, "seed": seed, "scenario": scenario}
    )
    env = ChaseEnv(config)
    try:
        env.reset()
        return env.frame()
    finally:
        env.close()


def wire_observation(o: StepOutcome) -> Observation:
    """The observation of a step outcome as it travels (``visible``: a box was observed)."""
    v = o.observation
    return Observation.model_construct(
        x_low=v[0],
        y_low=v[1],
        x_high=v[2],
        y_high=v[3],
        v_x=v[4],
        v_y=v[5],
        v_z=v[6],
        yaw=v[7],
        visible=o.observed.box_px is not None,
    )


def _pose(state: RigidState) -> Pose:
    return Pose.model_construct(position=state.position, velocity=state.velocity, rpy=state.rpy())
