"""The chaser's forward-looking pinhole camera.

One set of intrinsics (fx = fy, principal point at the image centre) serves
both the oracle (projecting the intruder's hull points) and the renderer (the
OpenGL projection matrix is built from the same vertical FOV and aspect), so
the oracle box and the rendered drone agree to about a pixel. That needs one
correction: PyBullet's TinyRenderer samples pixel (c, r) at the continuous point
(c, r + 1) rather than at its centre, so everything it draws sits half a pixel right
of and above the ideal pinhole image (measured with a cube: +0.53 px in x, -0.49 px
in y, at 160x120 and 640x480 alike; EGL has none). ``project_hull`` adds that
offset, so the oracle box describes the frame the renderer actually makes. The camera is
fixed to the body: it pitches and rolls with it, as a real strapped-down
camera does. Camera frame: right, up, forward; pixels: u right, v down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as p

from shared_schemas.config import CameraConfig
from shared_schemas.sim import CameraIntrinsics
from sim_server.quadrotor import RigidState, Vec3

SKY_RGB = (158, 196, 230)
NEAR_M = 0.05
FAR_M = 1500.0

TINY_RENDERER_OFFSET_PX = (0.5, -0.5)
"""Where the TinyRenderer draws a point, relative to the ideal pinhole projection."""

PixelBox = tuple[float, float, float, float]
"""x_low, y_low, x_high, y_high in pixels (continuous: pixel i spans [i, i+1))."""


def pixel_box(seg: np.ndarray, body: int) -> PixelBox | None:
    """The box around ``body``'s pixels in a segmentation mask (pixel edges), or None."""
    ys, xs = np.nonzero(seg == body)
    if xs.size == 0:
        return None
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


@dataclass(frozen=True, slots=True)
class CameraPose:
    """The camera's optical centre and axes in the world frame."""

    eye: Vec3
    right: Vec3
    up: Vec3
    forward: Vec3


class PinholeCamera:
    def __init__(self, config: CameraConfig, mount: Vec3) -> None:
        self.config = config
        self.width = config.width
        self.height = config.height
        self.fx = (config.width / 2.0) / math.tan(math.radians(config.hfov_deg) / 2.0)
        self.fy = self.fx
        self.cx = config.width / 2.0
        self.cy = config.height / 2.0
        self.vfov_deg = math.degrees(2.0 * math.atan((config.height / 2.0) / self.fy))
        # EGL's OpenGL rasteriser samples pixel centres: measured unbiased as it is.
        self.render_offset_px = (0.0, 0.0) if config.renderer == "egl" else TINY_RENDERER_OFFSET_PX
        self.mount = mount
        tilt = math.radians(config.tilt_deg)
        # Camera axes in the body frame (x forward, y left, z up).
        self._body_axes = np.array(
            [
                [0.0, -1.0, 0.0],  # right
                [-math.sin(tilt), 0.0, math.cos(tilt)],  # up
                [math.cos(tilt), 0.0, math.sin(tilt)],  # forward
            ]
        )
        self.projection_matrix = p.computeProjectionMatrixFOV(
            self.vfov_deg, config.width / config.height, NEAR_M, FAR_M
        )

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(
            width=self.width,
            height=self.height,
            fx=self.fx,
            fy=self.fy,
            cx=self.cx,
            cy=self.cy,
            hfov_deg=self.config.hfov_deg,
            vfov_deg=self.vfov_deg,
        )

    def pose(self, body: RigidState) -> CameraPose:
        rot = np.array(body.rotation).reshape(3, 3)
        axes = self._body_axes @ rot.T  # rows: right, up, forward in world
        eye = np.array(body.position) + rot @ np.array(self.mount)
        return CameraPose(
            tuple(eye.tolist()),
            tuple(axes[0].tolist()),
            tuple(axes[1].tolist()),
            tuple(axes[2].tolist()),
        )

    def project_hull(
        self, pose: CameraPose, hull_body: np.ndarray, body: RigidState
    ) -> PixelBox | None:
        """Pixel box of a body's hull points, clipped to the image; None when out of view."""
        rot = np.array(body.rotation).reshape(3, 3)
        axes = np.array([pose.right, pose.up, pose.forward])
        offset = axes @ (np.array(body.position) - np.array(pose.eye))
        cam = hull_body @ (axes @ rot).T + offset
        depth = cam[:, 2]
        front = depth > NEAR_M
        if not front.any():
            return None
        cam = cam[front]
        u = self.cx + self.render_offset_px[0] + self.fx * cam[:, 0] / cam[:, 2]
        v = self.cy + self.render_offset_px[1] - self.fy * cam[:, 1] / cam[:, 2]
        x0 = max(0.0, float(u.min()))
        x1 = min(float(self.width), float(u.max()))
        y0 = max(0.0, float(v.min()))
        y1 = min(float(self.height), float(v.max()))
        if x1 <= x0 or y1 <= y0:
            return None
        return (x0, y0, x1, y1)

    def line_of_sight(
        self, client: int, pose: CameraPose, target_body: int, targets: list[Vec3]
    ) -> bool:
        """Whether any ray from the lens to ``targets`` reaches ``target_body`` unblocked."""
        hits = p.rayTestBatch([pose.eye] * len(targets), targets, physicsClientId=client)
        return any(hit[0] in (target_body, -1) for hit in hits)

    def view_matrix(self, pose: CameraPose) -> list[float]:
        target = tuple(e + f for e, f in zip(pose.eye, pose.forward, strict=True))
        return list(p.computeViewMatrix(pose.eye, target, pose.up))

    def render(
        self, client: int, pose: CameraPose, segmentation: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB frame (H x W x 3, uint8) and, when asked, the body-id segmentation mask."""
        renderer = (
            p.ER_BULLET_HARDWARE_OPENGL if self.config.renderer == "egl" else p.ER_TINY_RENDERER
        )
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, _, seg = p.getCameraImage(
            self.width,
            self.height,
            self.view_matrix(pose),
            self.projection_matrix,
            shadow=0,
            renderer=renderer,
            flags=flags,
            physicsClientId=client,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)
        rgb = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
        # TinyRenderer leaves the empty sky pure white; no body in the scene is.
        rgb[(rgb == 255).all(axis=2)] = SKY_RGB
        mask = np.asarray(seg).reshape(self.height, self.width) if segmentation else None
        return rgb, mask

    def render_with_box(
        self, client: int, pose: CameraPose, body: int
    ) -> tuple[np.ndarray, PixelBox | None]:
        """RGB frame and the box of ``body``'s own pixels in it, from one render (the
        mask costs the render a few per cent at most: bench/detector.py's render_mask)."""
        rgb, mask = self.render(client, pose, segmentation=True)
        assert mask is not None
        return rgb, pixel_box(mask, body)
