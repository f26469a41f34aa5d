"""The PyBullet world: one DIRECT client with ground, buildings and gravity.

Each environment owns one client, so envs never see each other's bodies and can
live side by side in one server process. The EGL renderer plugin, where asked
for, is loaded right after connecting: loaded after bodies, it renders blank.
"""

from __future__ import annotations

import ctypes.util
import math
import pkgutil
from dataclasses import dataclass

import numpy as np
import pybullet as p

from sim_server.errors import RendererUnavailable

Vec3 = tuple[float, float, float]

GROUND_HALF_SIZE_M = 2000.0
GROUND_RGBA = (0.36, 0.42, 0.30, 1.0)
BUILDING_RGBA = (0.62, 0.60, 0.56, 1.0)


@dataclass(frozen=True, slots=True)
class Building:
    """A box building standing on the ground."""

    x: float
    y: float
    half_x: float
    half_y: float
    height: float


def egl_available() -> bool:
    """Whether this machine has the libEGL that PyBullet's EGL plugin needs."""
    return ctypes.util.find_library("EGL") is not None


class World:
    """A physics client with the static scene; bodies are added by their owners."""

    def __init__(self, physics_hz: int, autopilot_hz: int, renderer: str = "tiny") -> None:
        self.physics_hz = physics_hz
        self.autopilot_hz = autopilot_hz
        self.client = p.connect(p.DIRECT)
        self.egl_plugin: int | None = None
        if renderer == "egl":
            self._load_egl()
        self.ground = -1
        self.buildings: list[int] = []

    def _load_egl(self) -> None:
        if not egl_available():
            p.disconnect(self.client)
            raise RendererUnavailable(
                "renderer 'egl' needs libEGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri)"
            )
        loader = pkgutil.get_loader("eglRenderer")
        path = loader.get_filename() if loader is not None else None  # type: ignore[attr-defined]
        plugin = p.loadPlugin(path, "_eglRendererPlugin", physicsClientId=self.client)
        if plugin < 0:
            p.disconnect(self.client)
            raise RendererUnavailable("PyBullet's EGL plugin failed to load")
        self.egl_plugin = plugin

    def build(self, buildings: list[Building]) -> None:
        """Clear the world and lay out ground and buildings for a new episode."""
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        # One stepSimulation call advances one autopilot period in physics_hz
        # substeps; Bullet keeps the applied motor forces over all of them.
        p.setTimeStep(1.0 / self.autopilot_hz, physicsClientId=c)
        p.setPhysicsEngineParameter(
            numSubSteps=self.physics_hz // self.autopilot_hz,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        ground_visual = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=(GROUND_HALF_SIZE_M, GROUND_HALF_SIZE_M, 0.01),
            visualFramePosition=(0.0, 0.0, -0.01),
            rgbaColor=GROUND_RGBA,
            physicsClientId=c,
        )
        self.ground = p.createMultiBody(0.0, plane, ground_visual, physicsClientId=c)
        self.buildings = [self._add_building(b) for b in buildings]

    def _add_building(self, b: Building) -> int:
        half = (b.half_x, b.half_y, b.height / 2.0)
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=BUILDING_RGBA, physicsClientId=self.client
        )
        return p.createMultiBody(
            0.0, shape, visual, basePosition=(b.x, b.y, b.height / 2.0), physicsClientId=self.client
        )

    def ignore_collisions(self, body: int, others: list[int]) -> None:
        """Let ``body`` pass through ``others``."""
        for other in others:
            p.setCollisionFilterPair(body, other, -1, -1, 0, physicsClientId=self.client)

    def step(self) -> None:
        """Advance one autopilot period."""
        p.stepSimulation(physicsClientId=self.client)

    def touching(self, body: int) -> bool:
        """Whether ``body`` is in contact with anything (ground, building, drone)."""
        return len(p.getContactPoints(bodyA=body, physicsClientId=self.client)) > 0

    def close(self) -> None:
        if p.isConnected(self.client):
            p.disconnect(self.client)


def random_buildings(
    rng: np.random.Generator, count: int, around: tuple[float, float], keep_clear: list[Vec3]
) -> list[Building]:
    """``count`` seeded box buildings scattered 25-300 m around ``around``.

    None stands within 12 m (horizontally) of a point in ``keep_clear``, so no
    drone spawns inside one.
    """
    out: list[Building] = []
    tries = 0
    while len(out) < count and tries < 50 * max(count, 1):
        tries += 1
        radius = float(rng.uniform(25.0, 300.0))
        angle = float(rng.uniform(-math.pi, math.pi))
        x = around[0] + radius * math.cos(angle)
        y = around[1] + radius * math.sin(angle)
        half_x, half_y = (float(v) for v in rng.uniform(3.0, 10.0, size=2))
        if any(math.hypot(x - k[0], y - k[1]) < 12.0 + max(half_x, half_y) for k in keep_clear):
            continue
        out.append(Building(x, y, half_x, half_y, float(rng.uniform(8.0, 40.0))))
    return out
