"""What the simulated ArduCopter reports: telemetry messages and their stream rates.

Everything here is in MAVLink's conventions, not the sim's: positions are NED metres
from home (north, east, down), attitude is roll/pitch/yaw of the FRD body in the NED
frame (yaw clockwise from north), rates are FRD body rates. ``Kinematics`` is the
snapshot the vehicle endpoint takes of the chaser after each physics step; the
builders only format it, so what a ground station sees is exactly what was flown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, TypeAlias

from pydantic import BaseModel, ConfigDict, Field
from pymavlink.dialects.v20 import ardupilotmega as mavlink

MavMessage: TypeAlias = Any
"""A pymavlink message object (pymavlink ships no type information)."""
ENCODER = mavlink.MAVLink(None)
"""Builds message objects; the link packs them with its own sequence numbers."""
EARTH_RADIUS_M = 6_378_137.0

HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
SYSTEM_TIME = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
VFR_HUD = mavlink.MAVLINK_MSG_ID_VFR_HUD
HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION

STREAMABLE = (
    HEARTBEAT,
    SYS_STATUS,
    SYSTEM_TIME,
    ATTITUDE,
    LOCAL_POSITION_NED,
    GLOBAL_POSITION_INT,
    VFR_HUD,
    HOME_POSITION,
    EXTENDED_SYS_STATE,
)
"""Messages a ground station can ask for with SET_MESSAGE_INTERVAL."""
REQUESTABLE = (*STREAMABLE, AUTOPILOT_VERSION)
"""Messages REQUEST_MESSAGE can ask for once."""

DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (SYS_STATUS, EXTENDED_SYS_STATE),
    mavlink.MAV_DATA_STREAM_POSITION: (LOCAL_POSITION_NED, GLOBAL_POSITION_INT),
    mavlink.MAV_DATA_STREAM_EXTRA1: (ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (VFR_HUD,),
    mavlink.MAV_DATA_STREAM_EXTRA3: (SYSTEM_TIME,),
}
"""REQUEST_DATA_STREAM's groups, as ArduCopter assigns these messages to them."""
DATA_STREAMS[mavlink.MAV_DATA_STREAM_ALL] = tuple(
    m for group in list(DATA_STREAMS.values()) for m in group
)

SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
)
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)


class Home(BaseModel):
    """Where the pad is on the globe (the sim's world origin is flat ground)."""

    model_config = ConfigDict(extra="forbid")

    lat_deg: float = Field(-35.363261, ge=-89.0, le=89.0, description="ArduPilot SITL's default")
    lon_deg: float = Field(149.165230, ge=-180.0, le=180.0)
    alt_m: float = Field(584.0, ge=-500.0, le=9000.0, description="above mean sea level")


@dataclass(frozen=True, slots=True)
class Kinematics:
    """The chaser as an autopilot reports it (NED from home, FRD body)."""

    time_s: float
    """Vehicle clock: seconds since the endpoint started (time_boot_ms / 1000)."""
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    roll: float
    pitch: float
    yaw: float
    """Heading, rad, clockwise from north, in [-pi, pi)."""
    rates: tuple[float, float, float]
    on_ground: bool

    @property
    def altitude(self) -> float:
        """Height above home, m (up)."""
        return -self.position[2]


@dataclass(frozen=True, slots=True)
class VehicleFlags:
    """The autopilot state the heartbeat and status messages carry."""

    custom_mode: int
    armed: bool
    guided_flag: bool
    landed_state: int


def heartbeat(flags: VehicleFlags) -> MavMessage:
    base = (
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    )
    if flags.guided_flag:
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if flags.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    state = mavlink.MAV_STATE_ACTIVE if flags.armed else mavlink.MAV_STATE_STANDBY
    return ENCODER.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR,
        mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base,
        flags.custom_mode,
        state,
    )


def _ms(k: Kinematics) -> int:
    return int(k.time_s * 1000.0) & 0xFFFFFFFF


def _lat_lon(home: Home, k: Kinematics) -> tuple[int, int]:
    n, e, _ = k.position
    lat = home.lat_deg + math.degrees(n / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return round(lat * 1e7), round(lon * 1e7)


def message(msg_id: int, k: Kinematics, flags: VehicleFlags, home: Home) -> MavMessage:
    """The message ``msg_id`` (one of ``REQUESTABLE``) describing the vehicle now."""
    n, e, d = k.position
    vn, ve, vd = k.velocity
    heading_deg = math.degrees(k.yaw) % 360.0
    if msg_id == HEARTBEAT:
        return heartbeat(flags)
    if msg_id == SYS_STATUS:
        return ENCODER.sys_status_encode(
            SENSORS, SENSORS, SENSORS, 100, 12600, -1, -1, 0, 0, 0, 0, 0, 0
        )
    if msg_id == SYSTEM_TIME:
        return ENCODER.system_time_encode(0, _ms(k))  # no GPS time in the sim: unix time 0
    if msg_id == ATTITUDE:
        p, q, r = k.rates
        return ENCODER.attitude_encode(_ms(k), k.roll, k.pitch, k.yaw, p, q, r)
    if msg_id == LOCAL_POSITION_NED:
        return ENCODER.local_position_ned_encode(_ms(k), n, e, d, vn, ve, vd)
    if msg_id == GLOBAL_POSITION_INT:
        lat, lon = _lat_lon(home, k)
        return ENCODER.global_position_int_encode(
            _ms(k),
            lat,
            lon,
            round((home.alt_m - d) * 1000.0),
            round(-d * 1000.0),
            round(vn * 100.0),
            round(ve * 100.0),
            round(vd * 100.0),
            round(heading_deg * 100.0) % 36000,
        )
    if msg_id == VFR_HUD:
        speed = math.hypot(vn, ve)
        throttle = 0 if k.on_ground and not flags.armed else 50
        return ENCODER.vfr_hud_encode(
            speed, speed, round(heading_deg) % 360, throttle, home.alt_m - d, -vd
        )
    if msg_id == HOME_POSITION:
        lat, lon = round(home.lat_deg * 1e7), round(home.lon_deg * 1e7)
        return ENCODER.home_position_encode(
            lat, lon, round(home.alt_m * 1000.0), 0.0, 0.0, 0.0, (1.0, 0.0, 0.0, 0.0), 0, 0, 0
        )
    if msg_id == EXTENDED_SYS_STATE:
        return ENCODER.extended_sys_state_encode(
            mavlink.MAV_VTOL_STATE_UNDEFINED, flags.landed_state
        )
    if msg_id == AUTOPILOT_VERSION:
        return ENCODER.autopilot_version_encode(
            CAPABILITIES, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0
        )
    raise ValueError(f"message {msg_id} is not one the vehicle sends")


class Streams:
    """Which messages go out how often (vehicle clock), as the ground stations asked."""

    DEFAULTS: dict[int, float] = {HEARTBEAT: 1.0}  # noqa: RUF012
    """ArduPilot always sends its 1 Hz heartbeat; the rest waits to be asked for."""

    def __init__(self, max_rate_hz: float) -> None:
        self.min_interval_s = 1.0 / max_rate_hz
        self.intervals: dict[int, float] = dict(self.DEFAULTS)
        self._next: dict[int, float] = {}
        self._once: list[int] = []

    def set_interval(self, msg_id: int, interval_s: float | None) -> None:
        """``None`` stops the stream; intervals below one physics tick are one tick."""
        if interval_s is None:
            self.intervals.pop(msg_id, None)
            self._next.pop(msg_id, None)
            return
        self.intervals[msg_id] = max(self.min_interval_s, interval_s)
        self._next.pop(msg_id, None)  # start the new rate now

    def default_interval(self, msg_id: int) -> float | None:
        return self.DEFAULTS.get(msg_id)

    def request_once(self, msg_id: int) -> None:
        self._once.append(msg_id)

    def due(self, now: float) -> list[int]:
        """Messages to send at vehicle time ``now``: one-offs first, then the streams."""
        out, self._once = self._once, []
        for msg_id, interval in self.intervals.items():
            nxt = self._next.get(msg_id, now)
            if now + 1e-9 >= nxt:
                out.append(msg_id)
                # Keep the cadence, but never try to catch up a backlog.
                self._next[msg_id] = max(nxt + interval, now + interval / 2)
        return out
