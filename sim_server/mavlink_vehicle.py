"""The env's chaser as a MAVLink vehicle: an ArduCopter in GUIDED that the sim flies.

A ``MavlinkVehicle`` owns a thread that steps one env's physics at the env's ``dt``
in (scaled) real time and speaks MAVLink on one link. Each tick, under the env's
own lock (the one the REST handlers take, so a render or a reset never interleaves
with a physics step), it:

1. reads every message that arrived and lets ``Copter`` (the autopilot logic) act
   on it: modes, arming, takeoff, setpoints, parameters, acknowledgements;
2. asks ``Copter`` what to fly, turns that NED velocity + yaw rate into the env's
   normalised action, and steps the env with it: the sim's own flight controller
   flies it, so what MAVLink commands is what the camera sees;
3. sends the telemetry that is due on the vehicle clock.

The episode and the pad. A new episode of the env starts the vehicle on the
ground, disarmed, right below where the env spawned the chaser, heading the same
way; home is that pad. Until the first takeoff of the episode completes the
intruder waits at its start point, hovering, and the env's episode clock stands
still; then the intruder sets off on its path and every later tick is one
``ChaseEnv.advance``. While disarmed nothing is stepped (the chaser rests on the
ground; the clock, heartbeats and telemetry go on). A REST reset of the env starts
a new episode and puts the vehicle back on its pad; REST steps are refused while a
vehicle drives the env. When the episode ends (the env's step limit or lost limit)
the vehicle stops moving and says so in a STATUSTEXT: reset the env to fly again.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager

import pybullet as p
from pydantic import BaseModel, ConfigDict, Field
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from shared_schemas.config import EnvConfig, ScenarioName, SpawnConfig
from shared_schemas.sim import VehicleStatus
from sim_server.copter import Copter, FlightTarget, Phase, wrap_pi
from sim_server.env import ChaseEnv, StepOutcome, wire_observation
from sim_server.errors import EnvNotFound, SimError
from sim_server.mavlink_link import VehicleLink
from sim_server.mavlink_telemetry import Home, Kinematics, message

log = logging.getLogger("chaser.mavlink")

EnvHolder = Callable[[], AbstractContextManager[ChaseEnv]]
"""Enters the env's lock and yields the env (``EnvRegistry.use`` bound to an id)."""
PAD_CLEARANCE_M = 0.002
MAX_LAG_S = 1.0
"""Behind the wall clock by more than this (a stalled machine): skip, do not sprint."""


class VehicleConfig(BaseModel):
    """One vehicle endpoint: where it talks, how fast its clock runs, who it is."""

    model_config = ConfigDict(extra="forbid")

    url: str = Field(description="udpout:HOST:PORT, udpin:HOST:PORT or tcpin:HOST:PORT")
    speedup: float = Field(1.0, ge=0.01, le=20.0, description="sim seconds per wall second")
    system_id: int = Field(1, ge=1, le=255)
    component_id: int = Field(mavlink.MAV_COMP_ID_AUTOPILOT1, ge=1, le=255)
    home: Home = Home()
    seed: int | None = Field(None, description="seed of the first episode if the env has none")


def vehicle_env_config(**overrides: object) -> EnvConfig:
    """An env made for flying over MAVLink rather than for training episodes.

    No step limit or lost limit worth the name (a flight is not an episode), 20 Hz
    control steps (a setpoint waits at most 50 ms for the physics), a straight-flying
    intruder, and the spawn altitude fixed at 15 m so a takeoff to 15 m meets the
    intruder where the policy expects it.
    """
    fields: dict[str, object] = {
        "scenario": ScenarioName.STRAIGHT,
        "dt": 0.05,
        "max_steps": 1_000_000,
        "lost_limit": 100_000,
        "spawn": SpawnConfig(min_altitude_m=15.0, max_altitude_m=15.0),
    }
    fields.update(overrides)
    return EnvConfig.model_validate(fields)


def lone_env_holder(env: ChaseEnv) -> EnvHolder:
    """A holder for an env outside any registry (tests, scripts): its own lock."""
    lock = threading.Lock()

    @contextmanager
    def hold() -> Iterator[ChaseEnv]:
        with lock:
            yield env

    return hold


class MavlinkVehicle:
    """One env's chaser behind one MAVLink link, flown by its own thread."""

    def __init__(self, hold: EnvHolder, config: VehicleConfig, env_id: str = "") -> None:
        self.config = config
        self.env_id = env_id
        self._hold = hold
        with hold() as env:
            self.dt = env.config.dt
            self._limits = env.config.action
        self.link = VehicleLink(config.url, config.system_id, config.component_id)
        self.copter = Copter(config.system_id, config.component_id, max_rate_hz=1.0 / self.dt)
        self.clock_s = 0.0
        self.error: str | None = None
        self._episode = -1
        self._pad: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._chase_started = False
        self._ended_said = False
        self._outcome: StepOutcome | None = None
        self._step = 0
        self._kin = Kinematics(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, 0, 0, (0, 0, 0), True)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-{env_id}", daemon=True)

    # ---- life cycle ------------------------------------------------------------------

    def start(self) -> MavlinkVehicle:
        with self._hold() as env:
            self._sync_episode(env)
            self._kin = self._read(env)
        self._thread.start()
        return self

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self.link.close()

    def __enter__(self) -> MavlinkVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        period = self.dt / self.config.speedup
        next_tick = time.monotonic()
        try:
            while not self._stop.is_set():
                # Serve messages as they come until the tick is due.
                while True:
                    wait = next_tick - time.monotonic()
                    for msg in self.link.receive(max(0.0, wait)):
                        self.copter.handle(msg, self._kin)
                    self._flush()
                    if wait <= 0 or self._stop.is_set():
                        break
                self._tick()
                next_tick += period
                if time.monotonic() - next_tick > MAX_LAG_S:
                    next_tick = time.monotonic()
        except EnvNotFound:
            self.error = "the env was deleted"
        except Exception as exc:  # a crashed vehicle must say why, not vanish
            log.exception("MAVLink vehicle %s failed", self.env_id)
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.link.close()

    def _flush(self) -> None:
        outbox, self.copter.outbox = self.copter.outbox, []
        for msg in outbox:
            self.link.send(msg)

    # ---- one tick ------------------------------------------------------------------

    def _tick(self) -> None:
        with self._hold() as env:
            self._sync_episode(env)
            target = self.copter.update(self._kin)
            if target.motors:
                self._fly(env, target)
            self.clock_s += self.dt
            self._kin = self._read(env)
        self._flush()
        flags = self.copter.flags
        for msg_id in self.copter.streams.due(self.clock_s):
            self.link.send(message(msg_id, self._kin, flags, self.config.home))

    def _fly(self, env: ChaseEnv, target: FlightTarget) -> None:
        if env.needs_reset:
            if not self._ended_said:
                self._ended_said = True
                self.copter.text(mavlink.MAV_SEVERITY_CRITICAL, "Sim episode over: reset env")
            return
        if not self._chase_started and self.copter.phase is Phase.TAKEOFF:
            self._climb_before_chase(env, target)
            return
        if not self._chase_started:
            self._start_chase(env)
        self._outcome = env.advance(self._action(env, target))
        self._step = env.step_count

    def _action(self, env: ChaseEnv, target: FlightTarget) -> list[float]:
        """NED velocity + clockwise yaw rate as the env's heading-frame action in [-1, 1]."""
        vn, ve, vd = target.velocity
        yaw = env.chaser.read().yaw  # ENU heading, counter-clockwise from east
        c, s = math.cos(yaw), math.sin(yaw)
        forward, left, up = c * ve + s * vn, -s * ve + c * vn, -vd
        lim = self._limits
        scaled = (
            forward / lim.max_forward_mps,
            left / lim.max_lateral_mps,
            up / lim.max_vertical_mps,
            -target.yaw_rate / math.radians(lim.max_yaw_rate_dps),
        )
        return [max(-1.0, min(1.0, x)) for x in scaled]

    # ---- the episode under the vehicle ------------------------------------------------

    def _sync_episode(self, env: ChaseEnv) -> None:
        """A new episode (the first, or a REST reset): back to the pad, disarmed."""
        if self._episode < 0 and env.needs_reset:
            env.reset(seed=self.config.seed)
        if env.episode == self._episode:
            return
        self._episode = env.episode
        self._chase_started = False
        self._ended_said = False
        self._outcome = None
        self._step = 0
        self.copter.reset()
        c = env.world.client
        chaser = env.chaser.read()
        bottom = p.getAABB(env.chaser.body, physicsClientId=c)[0][2]
        x, y, z = chaser.position
        rest_z = z - bottom + PAD_CLEARANCE_M
        quat = p.getQuaternionFromEuler((0.0, 0.0, chaser.yaw))
        p.resetBasePositionAndOrientation(env.chaser.body, (x, y, rest_z), quat, physicsClientId=c)
        p.resetBaseVelocity(env.chaser.body, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        self._pad = (x, y, rest_z)
        # The intruder waits where it spawned until the chaser is up.
        p.resetBaseVelocity(env.intruder.body, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        env.intruder_ctl.reset_target((0.0, 0.0, 0.0), env.intruder.read().yaw)

    def _climb_before_chase(self, env: ChaseEnv, target: FlightTarget) -> None:
        """Fly the takeoff with the intruder hovering and the episode clock stopped."""
        vn, ve, vd = target.velocity
        now = env.time_s
        env.chaser_ctl.command((ve, vn, -vd), -target.yaw_rate, now)
        env.intruder_ctl.command((0.0, 0.0, 0.0), 0.0, now)
        dt = 1.0 / env.config.autopilot_hz
        for _ in range(env.config.autopilot_updates):
            for body, ctl in ((env.chaser, env.chaser_ctl), (env.intruder, env.intruder_ctl)):
                state = body.read()
                body.apply(ctl.update(state, dt, now), state, dt)
            env.world.step()

    def _start_chase(self, env: ChaseEnv) -> None:
        """The intruder sets off on its path as it would have at the episode's start."""
        start = env.path.start_reference()
        c = env.world.client
        p.resetBaseVelocity(env.intruder.body, start.velocity, (0, 0, 0), physicsClientId=c)
        env.intruder_ctl.reset_target(start.velocity, env.intruder.read().yaw)
        self._chase_started = True

    # ---- what the autopilot reports ----------------------------------------------------

    def _read(self, env: ChaseEnv) -> Kinematics:
        s = env.chaser.read()
        x, y, z = s.position
        hx, hy, hz = self._pad
        vx, vy, vz = s.velocity
        r = s.rotation
        w = s.angular_velocity
        # World (ENU) angular velocity into the FLU body, then FLU -> FRD.
        wb = (
            r[0] * w[0] + r[3] * w[1] + r[6] * w[2],
            r[1] * w[0] + r[4] * w[1] + r[7] * w[2],
            r[2] * w[0] + r[5] * w[1] + r[8] * w[2],
        )
        roll, pitch, yaw = s.rpy()
        return Kinematics(
            time_s=self.clock_s,
            position=(y - hy, x - hx, -(z - hz)),
            velocity=(vy, vx, -vz),
            roll=roll,
            pitch=-pitch,
            yaw=wrap_pi(math.pi / 2.0 - yaw),
            rates=(wb[0], -wb[1], -wb[2]),
            on_ground=env.world.touching(env.chaser.body) or z - hz < 0.05,
        )

    def status(self) -> VehicleStatus:
        """A snapshot for the REST API (read from another thread: values, not locks)."""
        k, outcome, copter = self._kin, self._outcome, self.copter
        observation = None if outcome is None else wire_observation(outcome)
        return VehicleStatus(
            env_id=self.env_id,
            url=self.link.bound_url,
            running=self.running and self.error is None,
            error=self.error,
            time_s=k.time_s,
            mode=copter.mode.name,
            custom_mode=int(copter.mode),
            armed=copter.armed,
            phase=copter.phase.value,
            chase_started=self._chase_started,
            position_ned=k.position,
            velocity_ned=k.velocity,
            heading_deg=math.degrees(k.yaw) % 360.0,
            peers=self.link.peers,
            step=self._step,
            observation=observation,
        )


class VehicleBusy(SimError):
    """A second vehicle for one env, or a REST step on an env a vehicle drives."""

    status = 409
    code = "vehicle_busy"


class NoVehicle(SimError):
    status = 404
    code = "no_vehicle"

    def __init__(self, env_id: str) -> None:
        super().__init__(f"env {env_id!r} has no MAVLink vehicle")


class VehicleTable:
    """The vehicle endpoints of one sim server, by env id."""

    def __init__(self) -> None:
        self._vehicles: dict[str, MavlinkVehicle] = {}
        self._lock = threading.Lock()

    def attach(self, env_id: str, hold: EnvHolder, config: VehicleConfig) -> MavlinkVehicle:
        with self._lock:
            old = self._vehicles.get(env_id)
            if old is not None and old.running:
                raise VehicleBusy(
                    f"env {env_id!r} already has a MAVLink vehicle on {old.link.bound_url}"
                )
            vehicle = MavlinkVehicle(hold, config, env_id)
            self._vehicles[env_id] = vehicle.start()
            return vehicle

    def get(self, env_id: str) -> MavlinkVehicle:
        with self._lock:
            vehicle = self._vehicles.get(env_id)
        if vehicle is None:
            raise NoVehicle(env_id)
        return vehicle

    def drives(self, env_id: str) -> bool:
        with self._lock:
            vehicle = self._vehicles.get(env_id)
        return vehicle is not None and vehicle.running

    def detach(self, env_id: str) -> bool:
        with self._lock:
            vehicle = self._vehicles.pop(env_id, None)
        if vehicle is None:
            return False
        vehicle.stop()
        return True

    def all(self) -> list[MavlinkVehicle]:
        with self._lock:
            return list(self._vehicles.values())

    def close(self) -> None:
        for env_id in [v.env_id for v in self.all()]:
            self.detach(env_id)
