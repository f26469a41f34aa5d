"""An ArduCopter-GUIDED-like velocity controller.

It takes what a companion computer sends ArduCopter in GUIDED mode (a velocity
setpoint in the world frame and a yaw rate) and closes the same cascade a real
autopilot does: the velocity target slews toward the setpoint at a bounded
acceleration, a PI velocity loop with drag feed-forward gives an acceleration,
that acceleration is limited by the maximum tilt and becomes a thrust vector,
a geometric attitude controller (Lee et al. 2010) turns the thrust direction
and heading into body torques, and the mixer turns those into motor thrusts.
With no setpoint for ``guided_timeout_s`` (ArduCopter's GUID_TIMEOUT, 3 s) it
brakes to a hover.
"""

from __future__ import annotations

import math

from sim_server.airframe import GuidedGains
from sim_server.quadrotor import Quadrotor, RigidState, Vec3

GRAVITY = 9.81


def _clamp(x: float, bound: float) -> float:
    """``x`` limited to [-bound, bound]."""
    return -bound if x < -bound else (bound if x > bound else x)


def wrap_angle(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class GuidedController:
    """Velocity + yaw-rate setpoints in, motor thrust commands out."""

    def __init__(self, vehicle: Quadrotor, gains: GuidedGains, max_climb_mps: float) -> None:
        self.vehicle = vehicle
        self.gains = gains
        self.max_climb = max_climb_mps
        self.tan_max_tilt = math.tan(math.radians(gains.max_tilt_deg))
        w = 2.0 * math.pi * gains.attitude_natural_hz
        wy = 2.0 * math.pi * gains.yaw_natural_hz
        self._k_att = (w * w, w * w, wy * wy)
        self._k_rate = (
            2.0 * gains.attitude_damping * w,
            2.0 * gains.attitude_damping * w,
            2.0 * gains.yaw_damping * wy,
        )
        self.setpoint: Vec3 = (0.0, 0.0, 0.0)
        self.yaw_rate = 0.0
        self.last_setpoint_time = -math.inf
        self.target: Vec3 = (0.0, 0.0, 0.0)
        """The slewed velocity target the loop tracks (ArduCopter's shaped target)."""
        self._integral = [0.0, 0.0, 0.0]
        self._yaw_target: float | None = None

    def command(self, velocity: Vec3, yaw_rate: float, now: float) -> None:
        """A new GUIDED setpoint: world-frame velocity (m/s) and yaw rate (rad/s)."""
        self.setpoint = velocity
        self.yaw_rate = yaw_rate
        self.last_setpoint_time = now

    def timed_out(self, now: float) -> bool:
        return now - self.last_setpoint_time > self.gains.guided_timeout_s

    def reset_target(self, velocity: Vec3, yaw: float) -> None:
        """Start already tracking ``velocity`` (a body spawned in motion)."""
        self.target = velocity
        self.setpoint = velocity
        self._yaw_target = yaw

    def update(self, state: RigidState, dt: float, now: float) -> list[float]:
        """Motor thrust commands for this physics substep."""
        g = self.gains
        if self.timed_out(now):
            sp: Vec3 = (0.0, 0.0, 0.0)
            yaw_rate = 0.0
        else:
            sp = self.setpoint
            yaw_rate = self.yaw_rate
        sp_z = _clamp(sp[2], self.max_climb)

        # Shape the target: bounded acceleration toward the setpoint.
        tx, ty, tz = self.target
        dx, dy = sp[0] - tx, sp[1] - ty
        step_h = g.max_horizontal_accel_mps2 * dt
        norm = math.hypot(dx, dy)
        if norm > step_h:
            dx, dy = dx * step_h / norm, dy * step_h / norm
        step_v = g.max_vertical_accel_mps2 * dt
        dz = _clamp(sp_z - tz, step_v)
        self.target = (tx + dx, ty + dy, tz + dz)
        ff = (dx / dt, dy / dt, dz / dt)

        # PI velocity loop with drag feed-forward (unrolled: this runs per autopilot tick).
        v = state.velocity
        # Feed-forward: the acceleration that cancels drag at the current velocity.
        fd = self.vehicle.drag_force(v)
        inv_mass = 1.0 / self.vehicle.mass
        drag = (-fd[0] * inv_mass, -fd[1] * inv_mass, -fd[2] * inv_mass)
        limit = g.integrator_limit_mps2
        ix, iy, iz = self._integral
        ex, ey, ez = self.target[0] - v[0], self.target[1] - v[1], self.target[2] - v[2]
        ix = _clamp(ix + g.velocity_i * ex * dt, limit)
        iy = _clamp(iy + g.velocity_i * ey * dt, limit)
        iz = _clamp(iz + g.velocity_z_i * ez * dt, limit)
        self._integral = [ix, iy, iz]
        acc = (
            g.velocity_p * ex + ix + ff[0] + drag[0],
            g.velocity_p * ey + iy + ff[1] + drag[1],
            g.velocity_z_p * ez + iz + ff[2] + drag[2],
        )

        # Limit vertical and horizontal acceleration, the latter by the tilt too.
        az = _clamp(acc[2], g.max_vertical_accel_mps2)
        lift = max(0.3 * GRAVITY, az + GRAVITY)
        ah_max = min(
            g.max_horizontal_accel_mps2 + abs(drag[0]) + abs(drag[1]), lift * self.tan_max_tilt
        )
        ax, ay = acc[0], acc[1]
        ah = math.hypot(ax, ay)
        if ah > ah_max:
            ax, ay = ax * ah_max / ah, ay * ah_max / ah

        # Desired body z axis along the thrust vector; heading from the yaw target.
        mass = self.vehicle.mass
        fx, fy, fz = mass * ax, mass * ay, mass * lift
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        b3 = (fx / fn, fy / fn, fz / fn)
        yaw = state.yaw
        if self._yaw_target is None:
            self._yaw_target = yaw
        # Integrate the yaw target but never let it run away from the real heading.
        lead = wrap_angle(self._yaw_target + yaw_rate * dt - yaw)
        lead = _clamp(lead, 0.5)
        self._yaw_target = wrap_angle(yaw + lead)
        c, s = math.cos(self._yaw_target), math.sin(self._yaw_target)
        # b2 = normalise(b3 x (c, s, 0)); b1 = b2 x b3
        b2 = (-b3[2] * s, b3[2] * c, b3[0] * s - b3[1] * c)
        n2 = math.sqrt(b2[0] * b2[0] + b2[1] * b2[1] + b2[2] * b2[2])
        b2 = (b2[0] / n2, b2[1] / n2, b2[2] / n2)
        b1 = (
            b2[1] * b3[2] - b2[2] * b3[1],
            b2[2] * b3[0] - b2[0] * b3[2],
            b2[0] * b3[1] - b2[1] * b3[0],
        )

        # Attitude error e_R = vee(Rd^T R - R^T Rd) / 2, body rates, torques.
        r = state.rotation
        c0 = (r[0], r[3], r[6])
        c1 = (r[1], r[4], r[7])
        c2 = (r[2], r[5], r[8])
        m01 = b1[0] * c1[0] + b1[1] * c1[1] + b1[2] * c1[2]
        m02 = b1[0] * c2[0] + b1[1] * c2[1] + b1[2] * c2[2]
        m10 = b2[0] * c0[0] + b2[1] * c0[1] + b2[2] * c0[2]
        m12 = b2[0] * c2[0] + b2[1] * c2[1] + b2[2] * c2[2]
        m20 = b3[0] * c0[0] + b3[1] * c0[1] + b3[2] * c0[2]
        m21 = b3[0] * c1[0] + b3[1] * c1[1] + b3[2] * c1[2]
        e_r = (0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01))
        w = state.angular_velocity
        # body rates = R^T w; desired body rate from the yaw rate (world z in body).
        wb = (
            c0[0] * w[0] + c0[1] * w[1] + c0[2] * w[2],
            c1[0] * w[0] + c1[1] * w[1] + c1[2] * w[2],
            c2[0] * w[0] + c2[1] * w[1] + c2[2] * w[2],
        )
        wd = (c0[2] * yaw_rate, c1[2] * yaw_rate, c2[2] * yaw_rate)
        inertia = self.vehicle.inertia
        torque = (
            inertia[0] * (-self._k_att[0] * e_r[0] - self._k_rate[0] * (wb[0] - wd[0]))
            + (inertia[2] - inertia[1]) * wb[1] * wb[2],
            inertia[1] * (-self._k_att[1] * e_r[1] - self._k_rate[1] * (wb[1] - wd[1]))
            + (inertia[0] - inertia[2]) * wb[2] * wb[0],
            inertia[2] * (-self._k_att[2] * e_r[2] - self._k_rate[2] * (wb[2] - wd[2])),
        )
        thrust = fx * c2[0] + fy * c2[1] + fz * c2[2]
        return self.vehicle.mix(max(0.0, thrust), torque)
