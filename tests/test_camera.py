"""Camera intrinsics, the oracle's projection against rendered pixels, occlusion."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Literal

import numpy as np
import pybullet as p
import pytest

from shared_schemas.config import CameraConfig
from sim_server.airframe import load_airframe
from sim_server.camera import SKY_RGB, PinholeCamera, pixel_box
from sim_server.quadrotor import Quadrotor, RigidState, hull_points
from sim_server.world import Building, World, egl_available


@pytest.fixture
def world() -> Iterator[World]:
    w = World(240, 60)
    w.build([])
    yield w
    w.close()


def place(
    world: World, position: tuple[float, float, float], rpy: tuple[float, float, float]
) -> Quadrotor:
    drone = Quadrotor(world.client, load_airframe(), position, 0.0)
    p.resetBasePositionAndOrientation(
        drone.body, position, p.getQuaternionFromEuler(rpy), physicsClientId=world.client
    )
    return drone


def test_intrinsics_match_the_image_and_fov() -> None:
    cam = PinholeCamera(CameraConfig(width=640, height=480, hfov_deg=80.0), (0.0, 0.0, 0.0))
    k = cam.intrinsics()
    assert k.fx == pytest.approx(320.0 / math.tan(math.radians(40.0)))
    assert k.fy == k.fx and (k.cx, k.cy) == (320.0, 240.0)
    assert math.tan(math.radians(k.vfov_deg / 2)) == pytest.approx(240.0 / k.fy)
    wide = PinholeCamera(CameraConfig(width=320, height=180, hfov_deg=80.0), (0.0, 0.0, 0.0))
    assert wide.intrinsics().vfov_deg < k.vfov_deg, "the aspect follows the image"


@pytest.mark.parametrize("seed", range(6))
def test_projection_matches_rendered_pixels_within_2px(world: World, seed: int) -> None:
    rng = np.random.default_rng(seed)
    config = CameraConfig(width=320, height=240)
    camera = PinholeCamera(config, load_airframe().camera_mount_m)
    chaser_rpy = tuple(float(v) for v in np.radians(rng.uniform([-25, -20, -180], [25, 20, 180])))
    chaser = place(world, (0.0, 0.0, 20.0), chaser_rpy)  # type: ignore[arg-type]
    state = chaser.read()
    pose = camera.pose(state)
    distance = float(rng.uniform(2.5, 12.0))
    # somewhere inside the view: a random ray within +-25 deg x +-18 deg of the axis
    ax, ay = np.radians(rng.uniform(-25, 25)), np.radians(rng.uniform(-18, 18))
    direction = (
        np.array(pose.forward)
        + math.tan(ax) * np.array(pose.right)
        + math.tan(ay) * np.array(pose.up)
    )
    target = np.array(pose.eye) + distance * direction / np.linalg.norm(direction)
    intruder_rpy = tuple(float(v) for v in np.radians(rng.uniform([-20, -20, -180], [20, 20, 180])))
    intruder = place(world, tuple(target.tolist()), intruder_rpy)  # type: ignore[arg-type]
    box = camera.project_hull(pose, hull_points(world.client, intruder.body), intruder.read())
    assert box is not None
    _, mask = camera.render(world.client, pose, segmentation=True)
    assert mask is not None
    rendered = pixel_box(mask, intruder.body)
    assert rendered is not None
    assert np.max(np.abs(np.array(box) - np.array(rendered))) <= 2.0, (box, rendered)


@pytest.mark.parametrize("renderer", ["tiny", "egl"])
@pytest.mark.parametrize("size", [(160, 120), (640, 480)])
def test_projected_edges_are_unbiased_against_the_renderer(
    size: tuple[int, int], renderer: Literal["tiny", "egl"]
) -> None:
    """A cube's projected box and its rendered pixels agree on average to a fraction of
    a pixel: the TinyRenderer's half-pixel offset is accounted for (without it every
    edge was off by 0.5 px, a sixth of a distant drone's height); EGL has none."""
    if renderer == "egl" and not egl_available():
        pytest.skip("needs libEGL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri)")
    world = World(240, 60, renderer=renderer)
    world.build([])
    try:
        mean = _mean_edge_error(world, size, renderer)
    finally:
        world.close()
    assert np.all(np.abs(mean) < 0.15), mean


def _mean_edge_error(
    world: World, size: tuple[int, int], renderer: Literal["tiny", "egl"]
) -> np.ndarray:
    half = 0.3
    shape = p.createVisualShape(p.GEOM_BOX, halfExtents=[half] * 3, physicsClientId=world.client)
    cube = p.createMultiBody(0, baseVisualShapeIndex=shape, physicsClientId=world.client)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    config = CameraConfig(width=size[0], height=size[1], renderer=renderer)
    camera = PinholeCamera(config, (0.0, 0.0, 0.0))
    chaser = place(world, (0.0, 0.0, 20.0), (0.0, 0.0, 0.0))
    pose = camera.pose(chaser.read())
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(40):
        position = (
            float(rng.uniform(6, 12)),
            float(rng.uniform(-2, 2)),
            20 + rng.uniform(-1.5, 1.5),
        )
        p.resetBasePositionAndOrientation(
            cube, position, (0, 0, 0, 1), physicsClientId=world.client
        )
        state = RigidState(position, (0.0, 0.0, 0.0), (1, 0, 0, 0, 1, 0, 0, 0, 1), (0.0, 0.0, 0.0))
        box = camera.project_hull(pose, corners, state)
        _, mask = camera.render(world.client, pose, segmentation=True)
        assert box is not None and mask is not None
        rendered = pixel_box(mask, cube)
        assert rendered is not None
        errors.append(np.array(rendered) - np.array(box))
    return np.asarray(np.mean(errors, axis=0))


def test_camera_rolls_with_the_body(world: World) -> None:
    camera = PinholeCamera(CameraConfig(), load_airframe().camera_mount_m)
    intruder = place(world, (12.0, 0.0, 23.0), (0.0, 0.0, 0.0))
    hull = hull_points(world.client, intruder.body)
    angles = []
    for roll_deg in (0.0, 30.0):
        chaser = place(world, (0.0, 0.0, 20.0), (math.radians(roll_deg), 0.0, 0.0))
        box = camera.project_hull(camera.pose(chaser.read()), hull, intruder.read())
        assert box is not None
        u, v = (box[0] + box[2]) / 2 - camera.cx, (box[1] + box[3]) / 2 - camera.cy
        angles.append(math.degrees(math.atan2(u, -v)))
        p.removeBody(chaser.body, physicsClientId=world.client)
    assert angles[0] == pytest.approx(0.0, abs=1.0), "straight above the centre when level"
    assert angles[1] - angles[0] == pytest.approx(-30.0, abs=2.0), "rolling right turns it left"


def test_out_of_view_and_occluded(world: World) -> None:
    camera = PinholeCamera(CameraConfig(), load_airframe().camera_mount_m)
    chaser = place(world, (0.0, 0.0, 20.0), (0.0, 0.0, 0.0))
    pose = camera.pose(chaser.read())
    behind = place(world, (-10.0, 0.0, 20.0), (0.0, 0.0, 0.0))
    hull = hull_points(world.client, behind.body)
    assert camera.project_hull(pose, hull, behind.read()) is None
    ahead = place(world, (30.0, 0.0, 20.0), (0.0, 0.0, 0.0))
    assert camera.project_hull(pose, hull, ahead.read()) is not None
    assert camera.line_of_sight(world.client, pose, ahead.body, [(30.0, 0.0, 20.0)])
    world.build([Building(15.0, 0.0, 2.0, 2.0, 40.0)])
    chaser = place(world, (0.0, 0.0, 20.0), (0.0, 0.0, 0.0))
    ahead = place(world, (30.0, 0.0, 20.0), (0.0, 0.0, 0.0))
    pose = camera.pose(chaser.read())
    assert not camera.line_of_sight(world.client, pose, ahead.body, [(30.0, 0.0, 20.0)])


def test_render_shows_sky_above_and_ground_below(world: World) -> None:
    camera = PinholeCamera(CameraConfig(width=160, height=120), load_airframe().camera_mount_m)
    chaser = place(world, (0.0, 0.0, 20.0), (0.0, 0.0, 0.0))
    rgb, mask = camera.render(world.client, camera.pose(chaser.read()))
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8 and mask is None
    assert tuple(rgb[5, 80]) == SKY_RGB
    assert tuple(rgb[115, 80]) != SKY_RGB


def test_egl_renderer_renders_or_is_refused_clearly() -> None:
    from shared_schemas.config import EnvConfig
    from sim_server.env import ChaseEnv
    from sim_server.errors import RendererUnavailable
    from sim_server.world import egl_available

    config = EnvConfig(seed=0, camera=CameraConfig(width=160, height=120, renderer="egl"))
    if not egl_available():
        with pytest.raises(RendererUnavailable, match="libEGL"):
            ChaseEnv(config)
        return
    env = ChaseEnv(config)
    env.reset()
    rgb = env.frame()
    env.close()
    assert rgb.shape == (120, 160, 3)
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 2, "EGL frame is not blank"
