"""The quadrotor's constants, read from the data files in ``assets/``.

Mass and inertia come from the URDF (one source for the physics); motors, drag,
the camera mount and the GUIDED controller's limits and gains come from
``airframe.json``, so a user tunes a different airframe without touching code.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

ASSETS = Path(__file__).parent / "assets"


class GuidedGains(BaseModel):
    """Limits and gains of the ArduCopter-GUIDED-like velocity controller."""

    model_config = ConfigDict(extra="forbid")

    max_tilt_deg: float = Field(gt=0.0, lt=80.0)
    max_horizontal_accel_mps2: float = Field(gt=0.0)
    max_vertical_accel_mps2: float = Field(gt=0.0)
    velocity_p: float = Field(gt=0.0, description="1/s, horizontal velocity loop")
    velocity_i: float = Field(ge=0.0)
    velocity_z_p: float = Field(gt=0.0)
    velocity_z_i: float = Field(ge=0.0)
    integrator_limit_mps2: float = Field(ge=0.0)
    attitude_natural_hz: float = Field(gt=0.0, description="roll/pitch closed loop")
    attitude_damping: float = Field(gt=0.0)
    yaw_natural_hz: float = Field(gt=0.0)
    yaw_damping: float = Field(gt=0.0)
    guided_timeout_s: float = Field(
        gt=0.0, description="hover when no setpoint arrived for this long (GUID_TIMEOUT)"
    )


class Airframe(BaseModel):
    """One quadrotor type: geometry file, motors, drag, camera mount, controller."""

    model_config = ConfigDict(extra="forbid")

    urdf: str
    motor_positions_m: list[tuple[float, float]] = Field(min_length=4, max_length=4)
    motor_spin: list[int] = Field(
        min_length=4, max_length=4, description="+1 counter-clockwise seen from above"
    )
    max_thrust_per_motor_n: float = Field(gt=0.0)
    motor_time_constant_s: float = Field(gt=0.0)
    yaw_moment_per_thrust_m: float = Field(gt=0.0)
    drag_horizontal_n_per_mps2: float = Field(ge=0.0)
    drag_vertical_n_per_mps2: float = Field(ge=0.0)
    camera_mount_m: tuple[float, float, float]
    guided: GuidedGains

    @property
    def urdf_path(self) -> Path:
        return ASSETS / self.urdf


@lru_cache(maxsize=4)
def load_airframe(path: Path = ASSETS / "airframe.json") -> Airframe:
    """Parse and validate an airframe file once per process."""
    return Airframe.model_validate_json(path.read_text())
