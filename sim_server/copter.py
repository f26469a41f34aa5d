"""An ArduCopter as a companion computer sees it in GUIDED mode, minus the airframe.

``Copter`` is the autopilot's logic only: modes, arming, takeoff and landing, the
GUIDED velocity setpoint rules, the parameter table, and the answer to every
command. It reads a ``Kinematics`` snapshot and decides a ``FlightTarget`` (what the
flight controller should fly now); the vehicle endpoint feeds it messages and flies
that target with the sim's own controller. The rules follow ArduCopter:

* SET_POSITION_TARGET_LOCAL_NED is obeyed only in GUIDED and in the air; frames
  LOCAL_NED (1), LOCAL_OFFSET_NED (7), BODY_NED (8), BODY_OFFSET_NED (9); body-frame
  velocities are turned into north/east by the heading *when received*; any other
  frame, a NaN, an absurd value or a mask that is not a velocity command makes the
  vehicle hold (zero velocity); there is no ACK; with no new setpoint for
  GUID_TIMEOUT seconds the vehicle stops.
* type_mask: position and acceleration ignored (bits 0-2 and 6-8 set), velocity
  used (bits 3-5 clear); yaw (bit 10 clear, 2503) or yaw rate (bit 11 clear, 1479)
  or neither (3527).
* Every COMMAND_LONG / COMMAND_INT gets a COMMAND_ACK; unknown ones UNSUPPORTED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_server.mavlink_telemetry import (
    AUTOPILOT_VERSION,
    DATA_STREAMS,
    ENCODER,
    REQUESTABLE,
    STREAMABLE,
    Kinematics,
    MavMessage,
    Streams,
    VehicleFlags,
)

Vec3 = tuple[float, float, float]

MASK_POSITION = 0b111
MASK_VELOCITY = 0b111 << 3
MASK_ACCEL = 0b111 << 6
MASK_YAW = 1 << 10
MASK_YAW_RATE = 1 << 11
VELOCITY_YAW_RATE = 1479
VELOCITY_YAW = 2503
FRAMES_LOCAL = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
FRAMES_BODY = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
ABSURD_SPEED_MPS = 100.0
"""A setpoint faster than this is a bug upstream, not a wish: hold instead."""
ABSURD_YAW_RATE = 20.0
"""rad/s, as ABSURD_SPEED_MPS."""
YAW_GAIN = 2.0
"""Yaw rate per radian of heading error when flying to a yaw target (mask 2503)."""
TAKEOFF_TOLERANCE_M = 0.25
TAKEOFF_MAX_M = 500.0
LANDED_SPEED_MPS = 0.3
LANDED_CONFIRM_S = 0.5
"""Still on the ground this long while landing: touched down (ArduCopter waits ~1 s)."""
FORCE_DISARM_MAGIC = 21196


class CopterMode(IntEnum):
    """The ArduCopter flight modes the sim flies (custom_mode numbers)."""

    STABILIZE = 0
    GUIDED = 4
    LOITER = 5
    LAND = 9
    BRAKE = 17


GUIDED_FLAG_MODES = (CopterMode.GUIDED, CopterMode.LOITER, CopterMode.BRAKE)
"""Modes whose heartbeat sets MAV_MODE_FLAG_GUIDED_ENABLED, as ArduCopter's does."""
ARMABLE_MODES = (CopterMode.STABILIZE, CopterMode.GUIDED, CopterMode.LOITER)


class Phase(StrEnum):
    LANDED = "landed"
    TAKEOFF = "takeoff"
    FLYING = "flying"
    LANDING = "landing"


LANDED_STATES = {
    Phase.LANDED: mavlink.MAV_LANDED_STATE_ON_GROUND,
    Phase.TAKEOFF: mavlink.MAV_LANDED_STATE_TAKEOFF,
    Phase.FLYING: mavlink.MAV_LANDED_STATE_IN_AIR,
    Phase.LANDING: mavlink.MAV_LANDED_STATE_LANDING,
}


class CopterParams(BaseModel):
    """The parameter table a ground station reads and writes (ArduCopter's names, units).

    Only these exist; WPNAV_SPEED, ANGLE_MAX and the ids reflect the sim's airframe and
    action limits and are read-only (a PARAM_SET answers with the value unchanged).
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    GUID_TIMEOUT: float = Field(3.0, ge=0.1, le=5.0, description="s without setpoint: stop")
    WPNAV_SPEED: float = Field(1500.0, description="cm/s, horizontal speed limit (read-only)")
    WPNAV_SPEED_UP: float = Field(250.0, ge=10.0, le=1000.0, description="cm/s, takeoff climb")
    WPNAV_SPEED_DN: float = Field(150.0, ge=10.0, le=500.0, description="cm/s, LAND high")
    LAND_SPEED: float = Field(50.0, ge=30.0, le=200.0, description="cm/s, LAND final")
    LAND_ALT_LOW: float = Field(1000.0, ge=100.0, le=10000.0, description="cm, LAND slows")
    DISARM_DELAY: float = Field(10.0, ge=0.0, le=127.0, description="s armed on the ground")
    ANGLE_MAX: float = Field(3500.0, description="cdeg, max lean (read-only)")
    FRAME_CLASS: float = Field(1.0, description="1 = quad (read-only)")
    SYSID_THISMAV: float = Field(1.0, description="read-only here")

    READ_ONLY: ClassVar[frozenset[str]] = frozenset(
        {"WPNAV_SPEED", "ANGLE_MAX", "FRAME_CLASS", "SYSID_THISMAV"}
    )

    def names(self) -> list[str]:
        return list(type(self).model_fields)


@dataclass(frozen=True, slots=True)
class FlightTarget:
    """What the flight controller flies now: NED velocity and clockwise yaw rate."""

    motors: bool
    """False: disarmed or idling on the ground, nothing moves."""
    velocity: Vec3 = (0.0, 0.0, 0.0)
    yaw_rate: float = 0.0


@dataclass(slots=True)
class GuidedSetpoint:
    velocity: Vec3
    yaw_rate: float | None
    yaw: float | None
    received_s: float


def wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def rotate_body_to_ned(forward: float, right: float, heading: float) -> tuple[float, float]:
    """A body-frame (forward, right) vector as (north, east) for ``heading`` (cw from N)."""
    c, s = math.cos(heading), math.sin(heading)
    return c * forward - s * right, s * forward + c * right


class Copter:
    """Modes, arming, takeoff, landing, GUIDED setpoints, params, commands."""

    def __init__(
        self,
        system_id: int,
        component_id: int,
        max_rate_hz: float,
        params: CopterParams | None = None,
    ) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.params = params or CopterParams(SYSID_THISMAV=float(system_id))
        self.streams = Streams(max_rate_hz)
        self.mode = CopterMode.STABILIZE
        self.armed = False
        self.phase = Phase.LANDED
        self.takeoff_altitude = 0.0
        self.setpoint: GuidedSetpoint | None = None
        self.hold_reason: str | None = None
        self._armed_since = 0.0
        self._still_since: float | None = None
        self.outbox: list[MavMessage] = []
        """Replies and status texts waiting to be sent."""

    # ---- state -----------------------------------------------------------------------

    @property
    def flags(self) -> VehicleFlags:
        return VehicleFlags(
            custom_mode=int(self.mode),
            armed=self.armed,
            guided_flag=self.mode in GUIDED_FLAG_MODES,
            landed_state=LANDED_STATES[self.phase],
        )

    @property
    def airborne(self) -> bool:
        return self.phase is not Phase.LANDED

    def text(self, severity: int, text: str) -> None:
        self.outbox.append(ENCODER.statustext_encode(severity, text.encode()[:50]))

    def reset(self) -> None:
        """Back on the pad, disarmed (a new episode of the env under the vehicle)."""
        self.mode = CopterMode.STABILIZE
        self.armed = False
        self.phase = Phase.LANDED
        self.setpoint = None
        self.hold_reason = None
        self._still_since = None

    # ---- messages in ---------------------------------------------------------------

    def _for_me(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.system_id):
            return False
        return target_component is None or target_component in (0, self.component_id)

    def handle(self, msg: MavMessage, k: Kinematics) -> None:
        """React to one message from a ground station or companion computer."""
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            if self._for_me(msg.target_system, msg.target_component):
                params = (msg.param1, msg.param2, msg.param3, msg.param4)
                rest = (msg.param5, msg.param6, msg.param7)
                self._command(msg, msg.command, (*params, *rest), k)
        elif kind == "COMMAND_INT":
            if self._for_me(msg.target_system, msg.target_component):
                params = (msg.param1, msg.param2, msg.param3, msg.param4)
                rest = (float(msg.x), float(msg.y), msg.z)
                self._command(msg, msg.command, (*params, *rest), k)
        elif kind == "SET_MODE":
            if self._for_me(msg.target_system):
                result = self._set_mode(msg.custom_mode, k)
                self._ack(msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg.target_system, msg.target_component):
                self._setpoint(msg, k)
        elif kind == "REQUEST_DATA_STREAM":
            if self._for_me(msg.target_system, msg.target_component):
                self._data_stream(msg.req_stream_id, msg.req_message_rate, msg.start_stop)
        elif kind == "PARAM_REQUEST_LIST":
            if self._for_me(msg.target_system, msg.target_component):
                for i, name in enumerate(self.params.names()):
                    self.outbox.append(self._param_value(name, i))
        elif kind == "PARAM_REQUEST_READ":
            if self._for_me(msg.target_system, msg.target_component):
                self._param_read(msg.param_id, msg.param_index)
        elif kind == "PARAM_SET":
            if self._for_me(msg.target_system, msg.target_component):
                self._param_set(msg.param_id, msg.param_value)
        elif kind == "MISSION_REQUEST_LIST" and self._for_me(
            msg.target_system, msg.target_component
        ):
            # No missions, fences or rally points: an empty list, so a GCS stops asking.
            self.outbox.append(
                ENCODER.mission_count_encode(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
                )
            )

    def _ack(self, msg: MavMessage, command: int, result: int) -> None:
        self.outbox.append(
            ENCODER.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _command(self, msg: MavMessage, command: int, p: tuple[float, ...], k: Kinematics) -> None:
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            if not math.isfinite(p[0]) or not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = mavlink.MAV_RESULT_UNSUPPORTED  # only custom (ArduPilot) modes
            else:
                result = self._set_mode(int(p[1]) if math.isfinite(p[1]) else -1, k)
        elif command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm(p[0], p[1], k)
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = self._takeoff(p[6], k)
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result = self._set_mode(CopterMode.LAND, k)
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._message_interval(p[0], p[1])
        elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if msg_id in REQUESTABLE:
                self.streams.request_once(msg_id)
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.streams.request_once(AUTOPILOT_VERSION)
            result = mavlink.MAV_RESULT_ACCEPTED
        self._ack(msg, command, result)

    def _set_mode(self, number: int, k: Kinematics) -> int:
        try:
            mode = CopterMode(number)
        except ValueError:
            self.text(mavlink.MAV_SEVERITY_WARNING, f"Mode {number} not available in the sim")
            return mavlink.MAV_RESULT_FAILED
        if mode is CopterMode.STABILIZE and self.airborne:
            # There is no pilot stick to fly STABILIZE with: refuse rather than fall.
            self.text(mavlink.MAV_SEVERITY_WARNING, "STABILIZE needs a pilot: refused in flight")
            return mavlink.MAV_RESULT_FAILED
        if mode is self.mode:
            return mavlink.MAV_RESULT_ACCEPTED
        self.mode = mode
        self.setpoint = None
        self.hold_reason = None
        if mode is CopterMode.LAND and self.airborne:
            self.phase = Phase.LANDING
            self._still_since = None
        elif mode is not CopterMode.LAND and self.phase is Phase.LANDING:
            self.phase = Phase.FLYING
        if mode is not CopterMode.GUIDED and self.phase is Phase.TAKEOFF:
            self.phase = Phase.FLYING  # takeoff is a GUIDED task: stop climbing, hold
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm(self, arm: float, force: float, k: Kinematics) -> int:
        if arm == 1.0:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if self.mode not in ARMABLE_MODES:
                self.text(mavlink.MAV_SEVERITY_CRITICAL, f"Arm: mode {self.mode.name} not armable")
                return mavlink.MAV_RESULT_FAILED
            self.armed = True
            self._armed_since = k.time_s
            self.text(mavlink.MAV_SEVERITY_INFO, "Arming motors")
            return mavlink.MAV_RESULT_ACCEPTED
        if arm == 0.0:
            if not self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if self.airborne:
                # ArduCopter would cut the motors on a forced disarm; the sim cannot fall
                # out of its own episode, so it refuses both kinds in flight.
                reason = "forced " if force == FORCE_DISARM_MAGIC else ""
                self.text(mavlink.MAV_SEVERITY_WARNING, f"Refused {reason}disarm in flight")
                return mavlink.MAV_RESULT_DENIED
            self.disarm()
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    def disarm(self) -> None:
        self.armed = False
        self.phase = Phase.LANDED
        self.setpoint = None
        self.text(mavlink.MAV_SEVERITY_INFO, "Disarming motors")

    def _takeoff(self, altitude: float, k: Kinematics) -> int:
        if not self.armed or self.mode is not CopterMode.GUIDED or self.airborne:
            return mavlink.MAV_RESULT_FAILED
        if not math.isfinite(altitude) or not 0.0 < altitude <= TAKEOFF_MAX_M:
            return mavlink.MAV_RESULT_FAILED
        self.takeoff_altitude = altitude
        self.phase = Phase.TAKEOFF
        self.setpoint = None
        return mavlink.MAV_RESULT_ACCEPTED

    def _message_interval(self, msg_id_f: float, interval_us: float) -> int:
        msg_id = int(msg_id_f) if math.isfinite(msg_id_f) else -1
        if msg_id not in STREAMABLE or not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us == -1:
            self.streams.set_interval(msg_id, None)
        elif interval_us == 0:
            self.streams.set_interval(msg_id, self.streams.default_interval(msg_id))
        elif interval_us > 0:
            self.streams.set_interval(msg_id, interval_us / 1e6)
        else:
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    def _data_stream(self, stream_id: int, rate_hz: int, start: int) -> None:
        for msg_id in DATA_STREAMS.get(stream_id, ()):
            on = start and rate_hz > 0
            self.streams.set_interval(msg_id, 1.0 / rate_hz if on else None)

    # ---- parameters -------------------------------------------------------------------

    def _param_value(self, name: str, index: int) -> MavMessage:
        value = float(getattr(self.params, name))
        return ENCODER.param_value_encode(
            name.encode(),
            value,
            mavlink.MAV_PARAM_TYPE_REAL32,
            len(self.params.names()),
            index,
        )

    def _param_read(self, raw_id: bytes | str, index: int) -> None:
        names = self.params.names()
        name = raw_id.decode(errors="replace") if isinstance(raw_id, bytes) else raw_id
        name = name.rstrip("\x00")
        if 0 <= index < len(names):
            name = names[index]
        if name in names:
            self.outbox.append(self._param_value(name, names.index(name)))

    def _param_set(self, raw_id: bytes | str, value: float) -> None:
        names = self.params.names()
        name = (raw_id.decode(errors="replace") if isinstance(raw_id, bytes) else raw_id).rstrip(
            "\x00"
        )
        if name not in names:
            return  # ArduPilot stays silent about unknown parameters
        if name not in CopterParams.READ_ONLY:
            try:
                setattr(self.params, name, value)
            except ValidationError:
                self.text(mavlink.MAV_SEVERITY_WARNING, f"{name}: {value:g} out of range")
        self.outbox.append(self._param_value(name, names.index(name)))

    # ---- setpoints ---------------------------------------------------------------------

    def _hold(self, k: Kinematics, reason: str) -> None:
        """ArduCopter's answer to a setpoint it cannot use: stop where it is."""
        self.setpoint = GuidedSetpoint((0.0, 0.0, 0.0), 0.0, None, k.time_s)
        self.hold_reason = reason

    def _setpoint(self, msg: MavMessage, k: Kinematics) -> None:
        if self.mode is not CopterMode.GUIDED or self.phase is not Phase.FLYING:
            return  # ignored outside GUIDED, and until the takeoff is done
        frame, mask = msg.coordinate_frame, msg.type_mask
        if frame not in FRAMES_LOCAL + FRAMES_BODY:
            self._hold(k, f"frame {frame} not supported")
            return
        uses_velocity = not mask & MASK_VELOCITY
        velocity_only = (mask & (MASK_POSITION | MASK_ACCEL)) == MASK_POSITION | MASK_ACCEL
        if not (uses_velocity and velocity_only):
            self._hold(k, f"type_mask {mask}: only velocity (+ yaw or yaw rate) is flown")
            return
        v = (msg.vx, msg.vy, msg.vz)
        use_yaw, use_rate = not mask & MASK_YAW, not mask & MASK_YAW_RATE
        numbers = [*v, msg.yaw if use_yaw else 0.0, msg.yaw_rate if use_rate else 0.0]
        if not all(math.isfinite(x) for x in numbers):
            self._hold(k, "NaN in setpoint")
            return
        if max(abs(x) for x in v) > ABSURD_SPEED_MPS or abs(numbers[4]) > ABSURD_YAW_RATE:
            self._hold(k, "absurd setpoint")
            return
        north, east = v[0], v[1]
        if frame in FRAMES_BODY:
            north, east = rotate_body_to_ned(v[0], v[1], k.yaw)
        yaw = None
        if use_yaw:
            relative = frame == mavlink.MAV_FRAME_BODY_OFFSET_NED
            yaw = wrap_pi(msg.yaw + (k.yaw if relative else 0.0))
        rate = msg.yaw_rate if use_rate and yaw is None else None
        self.setpoint = GuidedSetpoint((north, east, v[2]), rate, yaw, k.time_s)
        self.hold_reason = None

    # ---- each physics tick ---------------------------------------------------------------

    def update(self, k: Kinematics) -> FlightTarget:
        """Advance the mode logic to ``k`` and say what to fly until the next tick."""
        p = self.params
        if self.phase is Phase.LANDED:
            if self.armed and p.DISARM_DELAY > 0 and k.time_s - self._armed_since > p.DISARM_DELAY:
                self.text(mavlink.MAV_SEVERITY_INFO, "Auto disarm: no takeoff")
                self.disarm()
            return FlightTarget(motors=False)
        if self.phase is Phase.TAKEOFF:
            error = self.takeoff_altitude - k.altitude
            if error < TAKEOFF_TOLERANCE_M:
                self.phase = Phase.FLYING
                self.text(mavlink.MAV_SEVERITY_INFO, "Takeoff complete")
                return FlightTarget(motors=True)
            climb = min(p.WPNAV_SPEED_UP / 100.0, max(0.5, error))
            return FlightTarget(motors=True, velocity=(0.0, 0.0, -climb))
        if self.phase is Phase.LANDING:
            if k.on_ground and abs(k.velocity[2]) < LANDED_SPEED_MPS:
                if self._still_since is None:
                    self._still_since = k.time_s
                elif k.time_s - self._still_since >= LANDED_CONFIRM_S:
                    self.text(mavlink.MAV_SEVERITY_INFO, "Landed")
                    self.disarm()
                    return FlightTarget(motors=False)
            else:
                self._still_since = None
            fast = k.altitude > p.LAND_ALT_LOW / 100.0
            down = (p.WPNAV_SPEED_DN if fast else p.LAND_SPEED) / 100.0
            return FlightTarget(motors=True, velocity=(0.0, 0.0, down))
        # Flying: GUIDED follows its setpoint until it times out; the others hold.
        sp = self.setpoint
        if self.mode is not CopterMode.GUIDED or sp is None:
            return FlightTarget(motors=True)
        if self.hold_reason is None and k.time_s - sp.received_s > p.GUID_TIMEOUT:
            return FlightTarget(motors=True)
        rate = sp.yaw_rate or 0.0
        if sp.yaw is not None:
            rate = YAW_GAIN * wrap_pi(sp.yaw - k.yaw)
        return FlightTarget(motors=True, velocity=sp.velocity, yaw_rate=rate)
