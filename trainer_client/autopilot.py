"""A companion computer's link to an ArduPilot vehicle (or the sim's stand-in for one).

``Autopilot`` wraps one pymavlink connection and hides its pitfalls:

* ``recv_match`` hands back the *oldest* queued message, so nothing here waits on
  it: ``pump`` drains everything that arrived and keeps the newest of each type
  (and every COMMAND_ACK), and the readers look at those.
* ``wait_heartbeat`` takes the first heartbeat of anyone (a ground station too) and
  leaves ``target_component`` 0: ``connect`` waits for an *autopilot's* heartbeat
  and targets that system and component explicitly.
* ``udpin`` cannot send before it has heard from the vehicle: ``connect`` listens
  first, and the vehicle's heartbeat opens the way back.

Every command goes through ``command``: send, wait for the COMMAND_ACK of that
command, resend with ``confirmation`` + 1 when none comes, and raise a typed error
for a refusal or silence. Nothing here knows about policies or the sim.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

from pymavlink import mavutil

mavlink: Any = mavutil.mavlink  # the dialect module (ardupilotmega by default)

GUIDED = 4
ONBOARD_COMPUTER = int(mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
LAND = 9
VELOCITY_YAW_RATE_MASK = 1479
"""type_mask: position and acceleration ignored, yaw ignored: velocity + yaw rate."""
PUMP_LIMIT = 2000
"""Most messages one ``pump`` reads, so a flood cannot stall the control loop."""
RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}  # fmt: skip


class AutopilotError(Exception):
    """Base of what can go wrong talking to the vehicle."""


class NoVehicle(AutopilotError):
    """No autopilot heartbeat on the link in time."""


class LinkLost(AutopilotError):
    """The vehicle's heartbeats stopped."""


class CommandTimeout(AutopilotError):
    """No COMMAND_ACK after every retry."""


class CommandRefused(AutopilotError):
    """The vehicle answered, and not with ACCEPTED."""

    def __init__(self, command: int, result: int) -> None:
        name = RESULT_NAMES.get(result, str(result))
        super().__init__(f"command {command} refused: {name}")
        self.command = command
        self.result = result


@dataclass(frozen=True, slots=True)
class Telemetry:
    """The vehicle's state as the policy needs it (sim conventions, see shared_schemas.sim).

    ``forward``/``left``/``up``: velocity in the heading frame, m/s; ``yaw``: heading,
    rad, counter-clockwise from east; ``altitude``: above home, m.
    """

    forward: float
    left: float
    up: float
    yaw: float
    altitude: float
    time_s: float


class Autopilot:
    """One vehicle over one pymavlink connection string (``udpin:``, ``tcp:``, ``udpout:`` ...)."""

    def __init__(
        self,
        url: str,
        source_system: int = 255,
        source_component: int = ONBOARD_COMPUTER,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        link_timeout_s: float = 3.0,
    ) -> None:
        self.url = url
        self.conn = mavutil.mavlink_connection(
            url, source_system=source_system, source_component=source_component
        )
        self.command_timeout_s = command_timeout_s
        self.command_retries = command_retries
        self.link_timeout_s = link_timeout_s
        self.target_system = 0
        self.target_component = 0
        self.latest: dict[str, Any] = {}
        self.acks: list[tuple[float, Any]] = []
        self.last_heartbeat = -math.inf
        self._last_own_heartbeat = -math.inf

    # ---- receiving ---------------------------------------------------------------------

    def _from_vehicle(self, msg: Any) -> bool:
        return bool(
            msg.get_srcSystem() == self.target_system
            and msg.get_srcComponent() == self.target_component
        )

    def pump(self) -> None:
        """Read everything that has arrived; keep the newest of each type from the vehicle."""
        for _ in range(PUMP_LIMIT):
            msg = self.conn.recv_msg()
            if msg is None:
                break
            kind = msg.get_type()
            if kind == "BAD_DATA" or not self.target_system or not self._from_vehicle(msg):
                if kind == "HEARTBEAT" and not self.target_system:
                    self._adopt(msg)
                continue
            self.latest[kind] = msg
            if kind == "HEARTBEAT":
                self.last_heartbeat = time.monotonic()
            elif kind == "COMMAND_ACK":
                self.acks.append((time.monotonic(), msg))
                del self.acks[:-64]
        self._beat()

    def _adopt(self, hb: Any) -> None:
        """Target the first autopilot heard (not a ground station or another companion)."""
        if hb.autopilot == mavlink.MAV_AUTOPILOT_INVALID or hb.type == mavlink.MAV_TYPE_GCS:
            return
        self.target_system = hb.get_srcSystem()
        self.target_component = hb.get_srcComponent()
        self.conn.target_system = self.target_system
        self.conn.target_component = self.target_component
        self.latest["HEARTBEAT"] = hb
        self.last_heartbeat = time.monotonic()

    def _beat(self) -> None:
        """Our own 1 Hz heartbeat: a companion computer the vehicle can see."""
        now = time.monotonic()
        if now - self._last_own_heartbeat >= 1.0 and self.target_system:
            self._last_own_heartbeat = now
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )

    def wait(self, seconds: float) -> None:
        """Pump for ``seconds``, sleeping in ``select`` between arrivals."""
        deadline = time.monotonic() + seconds
        while True:
            self.pump()
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self.conn.select(min(left, 0.05))

    def connect(self, timeout_s: float = 30.0) -> Any:
        """Wait for an autopilot's heartbeat; raises ``NoVehicle``."""
        deadline = time.monotonic() + timeout_s
        while not self.target_system:
            if time.monotonic() > deadline:
                raise NoVehicle(f"no autopilot heartbeat on {self.url} in {timeout_s:g} s")
            self.wait(0.1)
        return self.latest["HEARTBEAT"]

    def check_link(self) -> None:
        """Raise ``LinkLost`` when the vehicle's heartbeats have stopped."""
        silent = time.monotonic() - self.last_heartbeat
        if silent > self.link_timeout_s:
            raise LinkLost(f"no heartbeat from the vehicle for {silent:.1f} s")

    # ---- state -------------------------------------------------------------------------

    @property
    def heartbeat(self) -> Any:
        return self.latest.get("HEARTBEAT")

    @property
    def armed(self) -> bool:
        hb = self.heartbeat
        return hb is not None and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> int | None:
        hb = self.heartbeat
        return None if hb is None else int(hb.custom_mode)

    def telemetry(self) -> Telemetry | None:
        """Velocity, heading, altitude from LOCAL_POSITION_NED + ATTITUDE, or None yet."""
        pos, att = self.latest.get("LOCAL_POSITION_NED"), self.latest.get("ATTITUDE")
        if pos is None or att is None:
            return None
        psi = att.yaw  # clockwise from north
        c, s = math.cos(psi), math.sin(psi)
        forward = c * pos.vx + s * pos.vy
        right = -s * pos.vx + c * pos.vy
        yaw = (math.pi / 2.0 - psi + math.pi) % (2.0 * math.pi) - math.pi
        return Telemetry(forward, -right, -pos.vz, yaw, -pos.z, pos.time_boot_ms / 1000.0)

    def wait_for(self, what: str, test: Any, timeout_s: float) -> None:
        """Pump until ``test()`` holds; raises ``AutopilotError`` naming ``what``."""
        deadline = time.monotonic() + timeout_s
        while not test():
            if time.monotonic() > deadline:
                raise AutopilotError(f"{what}: not seen within {timeout_s:g} s")
            self.check_link()
            self.wait(0.05)

    # ---- commands ------------------------------------------------------------------------

    def command(self, command: int, *params: float) -> None:
        """COMMAND_LONG, retried with confirmation + 1 until its ACK; raises unless ACCEPTED."""
        p = [*params, *[0.0] * (7 - len(params))]
        for confirmation in range(self.command_retries):
            sent = time.monotonic()
            self.conn.mav.command_long_send(
                self.target_system, self.target_component, command, confirmation, *p
            )
            deadline = sent + self.command_timeout_s
            while time.monotonic() < deadline:
                self.wait(0.02)
                for stamp, ack in self.acks:
                    if stamp < sent or ack.command != command:
                        continue
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + self.command_timeout_s
                        continue
                    self.acks.clear()
                    if ack.result != mavlink.MAV_RESULT_ACCEPTED:
                        raise CommandRefused(command, int(ack.result))
                    return
        raise CommandTimeout(
            f"command {command}: no COMMAND_ACK after {self.command_retries} tries"
        )

    def request_rate(self, msg_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511); ArduPilot also accepts REQUEST_DATA_STREAM."""
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz)

    def set_mode(self, mode: int, timeout_s: float = 5.0) -> None:
        self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        self.wait_for(f"mode {mode} in the heartbeat", lambda: self.mode == mode, timeout_s)

    def arm(self, timeout_s: float = 5.0) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.wait_for("armed in the heartbeat", lambda: self.armed, timeout_s)

    def takeoff(self, altitude_m: float) -> None:
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m)

    def velocity(self, forward: float, right: float, down: float, yaw_rate_cw: float) -> None:
        """A BODY_OFFSET_NED velocity + yaw-rate setpoint (no ACK exists for it)."""
        self.conn.mav.set_position_target_local_ned_send(
            0,
            self.target_system,
            self.target_component,
            mavlink.MAV_FRAME_BODY_OFFSET_NED,
            VELOCITY_YAW_RATE_MASK,
            0, 0, 0,
            forward, right, down,
            0, 0, 0,
            0, yaw_rate_cw,
        )  # fmt: skip

    def close(self) -> None:
        self.conn.close()
