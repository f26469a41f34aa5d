"""A quadrotor as a PyBullet rigid body driven by four motor thrusts.

The body is never teleported during flight: each physics substep reads its
state, turns four commanded motor thrusts (with first-order motor lag and
saturation) into the rigid-body wrench they produce, adds quadratic air drag
against the wind, and hands that to Bullet. The math is plain Python floats
because numpy's per-call overhead dominates on 3-vectors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from sim_server.airframe import Airframe

Vec3 = tuple[float, float, float]


@dataclass(slots=True)
class RigidState:
    """A body's state in the world frame (x east, y north, z up)."""

    position: Vec3
    velocity: Vec3
    rotation: tuple[float, ...]
    """Row-major 3x3 body-to-world rotation: columns are the body axes."""
    angular_velocity: Vec3
    """World frame, rad/s."""

    @property
    def yaw(self) -> float:
        r = self.rotation
        return math.atan2(r[3], r[0])

    def rpy(self) -> Vec3:
        r = self.rotation
        roll = math.atan2(r[7], r[8])
        pitch = -math.asin(max(-1.0, min(1.0, r[6])))
        return (roll, pitch, math.atan2(r[3], r[0]))


class Quadrotor:
    """One airframe instance in one PyBullet client."""

    def __init__(
        self,
        client: int,
        airframe: Airframe,
        position: Vec3,
        yaw: float,
        velocity: Vec3 = (0.0, 0.0, 0.0),
    ) -> None:
        self.client = client
        self.airframe = airframe
        orientation = p.getQuaternionFromEuler((0.0, 0.0, yaw))
        self.body = p.loadURDF(
            str(airframe.urdf_path),
            position,
            orientation,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )
        p.changeDynamics(
            self.body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=client
        )
        p.resetBaseVelocity(self.body, velocity, (0.0, 0.0, 0.0), physicsClientId=client)
        dyn = p.getDynamicsInfo(self.body, -1, physicsClientId=client)
        self.mass: float = dyn[0]
        self.inertia: Vec3 = tuple(dyn[2])
        self.max_thrust = airframe.max_thrust_per_motor_n
        self._xy = [(float(x), float(y)) for x, y in airframe.motor_positions_m]
        self._yaw_k = [-s * airframe.yaw_moment_per_thrust_m for s in airframe.motor_spin]
        self._mix = self._inverse_allocation()
        hover = self.mass * 9.81 / 4.0
        self.thrusts = [hover, hover, hover, hover]
        """Actual motor thrusts after lag, N."""
        self.wind: Vec3 = (0.0, 0.0, 0.0)

    def _inverse_allocation(self) -> tuple[tuple[float, ...], ...]:
        """Matrix taking (thrust, roll, pitch, yaw torque) to the four motor thrusts."""
        allocation = np.array(
            [
                [1.0, 1.0, 1.0, 1.0],
                [y for _, y in self._xy],
                [-x for x, _ in self._xy],
                self._yaw_k,
            ]
        )
        inverse = np.linalg.inv(allocation)
        return tuple(tuple(float(v) for v in row) for row in inverse)

    def read(self) -> RigidState:
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        vel, ang = p.getBaseVelocity(self.body, physicsClientId=self.client)
        return RigidState(pos, vel, p.getMatrixFromQuaternion(orn), ang)

    def mix(self, thrust: float, torque: Vec3) -> list[float]:
        """Motor thrust commands for a body wrench, each clipped to what a motor gives."""
        u = (thrust, torque[0], torque[1], torque[2])
        top = self.max_thrust
        out = []
        for row in self._mix:
            f = row[0] * u[0] + row[1] * u[1] + row[2] * u[2] + row[3] * u[3]
            out.append(0.0 if f < 0.0 else (top if f > top else f))
        return out

    def apply(self, commands: list[float], state: RigidState, dt: float) -> None:
        """Lag the motors toward ``commands`` and apply their wrench plus drag for ``dt``."""
        alpha = 1.0 - math.exp(-dt / self.airframe.motor_time_constant_s)
        f = self.thrusts
        for i in range(4):
            f[i] += alpha * (commands[i] - f[i])
        total = f[0] + f[1] + f[2] + f[3]
        tx = ty = tz = 0.0
        for (x, y), k, fi in zip(self._xy, self._yaw_k, f, strict=True):
            tx += y * fi
            ty -= x * fi
            tz += k * fi
        r = state.rotation
        dx, dy, dz = self.drag_force(state.velocity)
        force = (r[2] * total + dx, r[5] * total + dy, r[8] * total + dz)
        torque = (
            r[0] * tx + r[1] * ty + r[2] * tz,
            r[3] * tx + r[4] * ty + r[5] * tz,
            r[6] * tx + r[7] * ty + r[8] * tz,
        )
        p.applyExternalForce(
            self.body, -1, force, state.position, p.WORLD_FRAME, physicsClientId=self.client
        )
        p.applyExternalTorque(self.body, -1, torque, p.WORLD_FRAME, physicsClientId=self.client)

    def drag_force(self, velocity: Vec3) -> Vec3:
        """Quadratic air drag at ``velocity`` (world frame) against the wind, N."""
        wx, wy, wz = self.wind
        vx, vy, vz = velocity[0] - wx, velocity[1] - wy, velocity[2] - wz
        ch = self.airframe.drag_horizontal_n_per_mps2 * math.hypot(vx, vy)
        cv = self.airframe.drag_vertical_n_per_mps2 * abs(vz)
        return (-ch * vx, -ch * vy, -cv * vz)


HULL_RIM_POINTS = 16


def hull_points(client: int, body: int) -> np.ndarray:
    """Points on the body's visual surface (body frame, N x 3) whose projection bounds it.

    Box shapes give their corners, cylinders (rotors, motors) points on both rims,
    so the projected box of these points matches the rendered silhouette to about
    a pixel instead of the loose box of a bounding cuboid.
    """
    points: list[np.ndarray] = []
    angles = np.linspace(0.0, 2.0 * np.pi, HULL_RIM_POINTS, endpoint=False)
    for shape in p.getVisualShapeData(body, physicsClientId=client):
        geometry, dims, offset, orientation = shape[2], shape[3], shape[5], shape[6]
        rot = np.array(p.getMatrixFromQuaternion(orientation)).reshape(3, 3)
        if geometry == p.GEOM_BOX:
            half = np.array(dims) / 2.0
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
            local = signs * half
        elif geometry == p.GEOM_CYLINDER:
            length, radius = dims[0], dims[1]
            rim = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
            local = np.concatenate(
                [np.column_stack([rim, np.full(len(rim), z)]) for z in (-length / 2, length / 2)]
            )
        else:
            raise ValueError(f"hull of visual geometry type {geometry} is not supported")
        points.append(local @ rot.T + np.array(offset))
    return np.concatenate(points)
