"""``chaser fly``: the trained policy (or the PID) flying an ArduPilot vehicle over MAVLink.

The same code flies the sim's vehicle endpoint, ArduPilot SITL and a real
ArduCopter: it only speaks MAVLink to the vehicle and asks a ``BoxSource`` where
the intruder is. The flight:

1. wait for the autopilot's heartbeat; ask for ATTITUDE and LOCAL_POSITION_NED at
   the loop rate, GLOBAL_POSITION_INT and SYS_STATUS slower;
2. GUIDED (confirmed by the heartbeat's custom_mode), arm (confirmed by the armed
   bit), take off to ``altitude_m`` and wait until it is reached;
3. at ``rate_hz`` (10-20 Hz): the box from the source and the velocity and heading
   from telemetry make one observation row; the last ``history`` rows are the
   state; the controller's action in [-1, 1]^4 is scaled to the limits the policy
   was trained with, each velocity moved at most ``max_setpoint_change_mps`` per
   policy step (the env's own rule), and sent as a BODY_OFFSET_NED velocity +
   yaw-rate setpoint (type_mask 1479). A non-finite action, or a box older than
   ``stall_s``, sends zeros (hover) instead; a stall longer than ``max_stall_s``
   lands;
4. on Ctrl-C, SIGTERM, the end of ``duration_s``, a lost link or any error: LAND.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared_schemas.config import ActionLimits, EnvConfig
from shared_schemas.sim import OBSERVATION_SIZE
from trainer_client.autopilot import (
    GUIDED,
    LAND,
    ONBOARD_COMPUTER,
    Autopilot,
    AutopilotError,
    LinkLost,
    mavlink,
)
from trainer_client.box_sources import BoxReading, BoxSource, BoxSourceError
from trainer_client.policy import Controller

log = logging.getLogger("chaser.fly")

StopReason = Literal["duration", "interrupted", "link_lost", "source_lost", "error"]


class BridgeConfig(BaseModel):
    """How one flight goes; every field has the default a first sim flight wants."""

    model_config = ConfigDict(extra="forbid")

    mavlink: str = Field(description="pymavlink link string: udpin:, tcp:, udpout:, serial")
    altitude_m: float = Field(15.0, ge=1.0, le=120.0, description="takeoff height above home")
    rate_hz: float = Field(10.0, ge=10.0, le=20.0, description="setpoints per second")
    duration_s: float | None = Field(None, gt=0.0, description="chase time; None: until Ctrl-C")
    stall_s: float = Field(0.5, gt=0.0, description="a box older than this: send zeros")
    max_stall_s: float = Field(10.0, gt=0.0, description="stalled this long: land")
    connect_timeout_s: float = Field(30.0, gt=0.0)
    takeoff_timeout_s: float = Field(60.0, gt=0.0)
    link_timeout_s: float = Field(3.0, gt=0.0, description="no heartbeat this long: link lost")
    command_timeout_s: float = Field(1.0, gt=0.0, description="per try, waiting for the ACK")
    command_retries: int = Field(3, ge=1, le=10)
    land_wait_s: float = Field(0.0, ge=0.0, description="after LAND, wait this long to disarm")
    source_system: int = Field(255, ge=1, le=255)
    source_component: int = Field(ONBOARD_COMPUTER, ge=0, le=255)


class FlightReport(BaseModel):
    """What a flight did, for the log and for tests."""

    reason: StopReason
    detail: str = ""
    ticks: int = 0
    decisions: int = 0
    visible_ticks: int = 0
    stalled_ticks: int = 0
    nonfinite_actions: int = 0
    chase_s: float = 0.0
    rate_hz: float = Field(0.0, description="setpoints actually sent per second")
    max_late_ms: float = Field(0.0, description="worst lateness of a tick against its slot")
    landed_sent: bool = False
    disarmed: bool = False


class SetpointShaper:
    """Policy action → body velocity + yaw rate, as the env maps it (``ChaseEnv.advance``)."""

    def __init__(self, limits: ActionLimits) -> None:
        self.limits = limits
        self.scale = (
            limits.max_forward_mps,
            limits.max_lateral_mps,
            limits.max_vertical_mps,
            math.radians(limits.max_yaw_rate_dps),
        )
        self.setpoint = [0.0, 0.0, 0.0, 0.0]
        """forward, left, up (m/s), yaw rate (rad/s, counter-clockwise)."""

    def shape(self, action: np.ndarray) -> list[float]:
        """The next setpoint; a non-finite action gives zeros (and restarts the slew)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,) or not np.isfinite(a).all():
            return self.zero()
        a = np.clip(a, -1.0, 1.0)
        step = self.limits.max_setpoint_change_mps
        sp = self.setpoint
        for i in range(3):
            target = float(a[i]) * self.scale[i]
            sp[i] += max(-step, min(step, target - sp[i]))
        sp[3] = float(a[3]) * self.scale[3]
        return list(sp)

    def zero(self) -> list[float]:
        self.setpoint = [0.0, 0.0, 0.0, 0.0]
        return list(self.setpoint)


class StateStack:
    """The last ``history`` observation rows, oldest first, as the env stacks them."""

    def __init__(self, history: int) -> None:
        self.rows: collections.deque[list[float]] = collections.deque(maxlen=history)
        self.history = history

    def push(self, box: tuple[float, float, float, float] | None, v: tuple[float, ...]) -> None:
        row = [*(box if box is not None else (0.0, 0.0, 0.0, 0.0)), *v]
        assert len(row) == OBSERVATION_SIZE
        if not self.rows:
            self.rows.extend([row] * self.history)  # as the env's reset fills its history
        self.rows.append(row)

    def state(self) -> np.ndarray:
        return np.asarray(self.rows, dtype=np.float32)


class Bridge:
    """One flight of ``controller`` on the vehicle behind ``config.mavlink``."""

    def __init__(
        self,
        config: BridgeConfig,
        controller: Controller,
        env: EnvConfig,
        source: BoxSource,
    ) -> None:
        self.config = config
        self.controller = controller
        self.env = env
        self.source = source
        self.shaper = SetpointShaper(env.action)
        self.stack = StateStack(env.history)
        self.every = max(1, round(config.rate_hz * env.dt))
        """Ticks per policy decision: the policy's history rows are ``dt`` apart."""
        self.autopilot = Autopilot(
            config.mavlink,
            config.source_system,
            config.source_component,
            config.command_timeout_s,
            config.command_retries,
            config.link_timeout_s,
        )

    # ---- phases ------------------------------------------------------------------------

    def prepare(self) -> None:
        """Heartbeat, telemetry, GUIDED, arm, takeoff, altitude reached."""
        c, ap = self.config, self.autopilot
        hb = ap.connect(c.connect_timeout_s)
        log.info("vehicle %d/%d (type %d)", ap.target_system, ap.target_component, hb.type)
        fast = max(c.rate_hz, 10.0)
        for msg_id, hz in (
            (mavlink.MAVLINK_MSG_ID_ATTITUDE, fast),
            (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, fast),
            (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0),
            (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
        ):
            ap.request_rate(msg_id, hz)
        ap.set_mode(GUIDED)
        ap.arm()
        ap.takeoff(c.altitude_m)
        log.info("taking off to %.1f m", c.altitude_m)

        def reached() -> bool:
            t = ap.telemetry()
            return t is not None and t.altitude >= c.altitude_m - 0.5

        ap.wait_for(f"altitude {c.altitude_m:g} m", reached, c.takeoff_timeout_s)

    def chase(self, report: FlightReport) -> StopReason:
        """The control loop; returns why it ended (raises on a lost link)."""
        c, ap = self.config, self.autopilot
        period = 1.0 / c.rate_hz
        self.controller.reset(0)
        start = time.monotonic()
        last_good = start
        setpoint = self.shaper.zero()
        tick = 0
        while c.duration_s is None or time.monotonic() - start < c.duration_s:
            slot = start + tick * period
            late = time.monotonic() - slot
            if late < 0:
                ap.wait(-late)
                late = time.monotonic() - slot
            report.max_late_ms = max(report.max_late_ms, 1000.0 * late)
            ap.pump()
            ap.check_link()
            try:
                reading: BoxReading | None = self.source.read()
            except BoxSourceError as exc:
                log.warning("box source: %s", exc)
                reading = None
            now = time.monotonic()
            fresh = reading is not None and now - reading.seen_at <= c.stall_s
            telemetry = ap.telemetry()
            if fresh and telemetry is not None:
                last_good = now
                assert reading is not None
                report.visible_ticks += reading.box is not None
                if tick % self.every == 0:
                    t = telemetry
                    self.stack.push(reading.box, (t.forward, t.left, t.up, t.yaw))
                    action = self.controller.act(self.stack.state()[None])[0]
                    if not np.isfinite(action).all():
                        report.nonfinite_actions += 1
                    setpoint = self.shaper.shape(action)
                    report.decisions += 1
            else:
                if now - last_good > c.max_stall_s:
                    report.detail = f"no fresh box or telemetry for {now - last_good:.1f} s"
                    return "source_lost"
                report.stalled_ticks += 1
                setpoint = self.shaper.zero()
            forward, left, up, yaw_rate = setpoint
            ap.velocity(forward, -left, -up, -yaw_rate)
            tick += 1
            report.ticks = tick
            report.chase_s = time.monotonic() - start
        return "duration"

    def land(self, report: FlightReport) -> None:
        """LAND (mode 9); best effort on a lost link; optionally wait for the disarm."""
        ap = self.autopilot
        try:
            ap.set_mode(LAND, timeout_s=self.config.command_timeout_s * 2)
            report.landed_sent = True
            if self.config.land_wait_s > 0:
                ap.wait_for("disarmed", lambda: not ap.armed, self.config.land_wait_s)
                report.disarmed = True
        except AutopilotError as exc:
            log.error("LAND: %s", exc)
            report.detail = f"{report.detail}; LAND: {exc}".strip("; ")

    # ---- the whole flight --------------------------------------------------------------

    def fly(self) -> FlightReport:
        report = FlightReport(reason="error")
        airborne = False
        try:
            self.prepare()
            airborne = True
            report.reason = self.chase(report)
        except KeyboardInterrupt:
            report.reason = "interrupted"
        except SystemExit:
            report.reason = "interrupted"  # SIGTERM unwinds as SystemExit (chaser.cli)
        except LinkLost as exc:
            report.reason, report.detail = "link_lost", str(exc)
        except (AutopilotError, BoxSourceError) as exc:
            report.reason, report.detail = "error", str(exc)
        finally:
            if report.chase_s > 0:
                report.rate_hz = report.ticks / report.chase_s
            if airborne or self.autopilot.armed:
                self.land(report)
            self.autopilot.close()
            self.source.close()
        return report


def flight_controller(spec: str) -> tuple[Controller, EnvConfig]:
    """``pid`` or a policy file, with the env config it was trained under (limits, dt)."""
    from trainer_client.evaluate import load_controller
    from trainer_client.policy import load_policy

    if spec == "pid":
        env = EnvConfig()
        return load_controller("pid", env), env
    policy = load_policy(spec)
    trained = policy.meta.get("env")
    return policy, EnvConfig.model_validate(trained) if trained else EnvConfig()
