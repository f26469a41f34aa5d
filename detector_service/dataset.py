"""Labelled frames for the drone detector, rendered by the sim's own camera.

Each frame is the chaser's camera image in a ``ChaseEnv`` flying random actions,
labelled with the box of the intruder's own pixels in that render (its segmentation
mask): what a person annotating the frame would draw. Why not the oracle's hull
projection: at these resolutions the thin parts (rotor discs 8 mm thick, 12 mm legs)
fall between pixel centres and are never drawn, so the hull box is often a pixel
larger on a side than anything the image shows. Measured on 150 frames per
resolution, the pixels' own box reaches IoU >= 0.5 with the hull box in only 59 %
(160x120), 64 % (320x240) and 84 % (640x480) of frames: against hull labels, any
detector doing better has to guess at parts the image does not show. Each record
keeps both (``box_px`` the label, ``hull_box_px`` the oracle's); ``label="hull"``
writes hull labels instead. In a motion-blurred frame the drone is a smear, and
``blur_label="swept"`` labels the box it sweeps during the exposure (``swept_box``)
rather than its box at mid-exposure (``sharp_box_px``, kept in the record).

The scene and the image are randomised the way a deployment varies: intruder
distance and pose, chaser attitude, ground and building colours, ground and façade
textures (``sim_server.textures``), random box buildings, sun direction and
colour, sky gradient, night-like exposure, distance-dependent haze, motion blur,
sensor noise, JPEG artefacts, several resolutions, and frames with no intruder
(negatives).

Output is the standard YOLO layout, so YOLOv5/YOLOv8 can train on it too::

    OUT/images/{train,val,test,calib}/NNNNNN.png
    OUT/labels/{train,val,test,calib}/NNNNNN.txt   # "0 xc yc w h" normalised, empty = negative
    OUT/meta/{train,val,test,calib}.jsonl          # the conditions of each image
    OUT/data.yaml
    OUT/dataset.json                         # the DatasetConfig it was generated with

Each split draws from its own seed stream (``[seed, n]``, ``SPLIT_STREAMS``), so the
test split never shares an episode with training. The same config gives the same
labels and meta, byte for byte. The ``calib`` split holds only frames without an
intruder: the model card sets the confidence threshold on its false alarms. Why a
split of its own: 10 % of a validation split is a few hundred empty frames, and a
threshold chosen to box at most 5 % of 229 of them rests on 11 frames, so it moved
with the training seed alone.

``python -m detector_service.dataset --out DIR --train N --val N --test N --calib N --seed S``;
``--only calib --calib N`` adds (or rewrites) one split of an existing ``DIR``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import pybullet as p
from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared_schemas.config import CameraConfig, EnvConfig, SpawnConfig
from sim_server.camera import FAR_M, NEAR_M, PixelBox, pixel_box
from sim_server.env import ChaseEnv
from sim_server.textures import TextureBank, TextureConfig

SPLIT_STREAMS = {"train": 0, "val": 1, "test": 2, "calib": 4}
"""Split -> n of its seed stream ``[seed, n]``. Stream 3 is the texture bank's
(``BANK_STREAM``), drawn before the calibration split existed, so adding that split
left every other split's frames as they were."""
SPLITS = tuple(SPLIT_STREAMS)
BANK_STREAM = 3
NEGATIVES_ONLY = ("calib",)
"""Splits of frames without an intruder alone."""
PARTIAL_SUFFIX = ".partial"
"""A split being written lives beside the old one under this suffix until it is whole."""
CONFIG_FILE = "dataset.json"
"""The ``DatasetConfig`` a dataset was generated with, written beside ``data.yaml``: the
model card keeps it, so fresh frames can be drawn the way the card's were."""
DIGESTS_FILE = "digests.json"
"""Each split's SHA-256 digests (``split_digest``), written with ``dataset.json``: how a
user checks that the data they rendered is the data a model card was measured on."""
CLASS_NAMES = ("drone",)
HIDDEN_Z_M = -100.0
"""Where a negative frame parks the intruder: under the ground, out of every view."""

Range = tuple[float, float]
LabelSource = Literal["pixels", "hull"]
BlurLabel = Literal["swept", "sharp"]


class DatasetConfigError(ValueError):
    """A partial generation (``only``) whose config differs from the existing dataset's."""


def _env_spawn_elevation() -> tuple[float, float]:
    """The env's own spawn elevations, so the data's level episodes stay the env's."""
    spawn = SpawnConfig()
    return (spawn.min_elevation_deg, spawn.max_elevation_deg)


class DatasetConfig(BaseModel):
    """What to generate and how widely to randomise it."""

    model_config = ConfigDict(extra="forbid")

    out: Path = Field(Path("data/detector"), description="output folder (YOLO layout)")
    seed: int = Field(0, ge=0, description="root seed; each split draws from [seed, n]")
    train: int = Field(1000, ge=0, description="images in the train split")
    val: int = Field(200, ge=0, description="images in the val split")
    test: int = Field(200, ge=0, description="images in the test split")
    calib: int = Field(
        0,
        ge=0,
        description="images in the calibration split: frames without an intruder only, "
        "on whose false alarms the model card sets the confidence threshold",
    )
    resolutions: list[tuple[int, int]] = Field(
        [(640, 480), (320, 240), (160, 120)],
        min_length=1,
        description="(width, height), one per episode; 640x480 is the SPEC's default camera",
    )
    label: LabelSource = Field(
        "pixels",
        description="pixels: the box of the intruder's rendered pixels (segmentation mask); "
        "hull: the oracle's projection of its 3-D hull",
    )
    blur_label: BlurLabel = Field(
        "sharp",
        description="in a motion-blurred frame, swept: the box the drone sweeps during the "
        "exposure (what the image shows); sharp: its box at mid-exposure, as if unblurred",
    )
    supersample: int = Field(
        1,
        ge=1,
        le=4,
        description="render at this many times the width and height and average down, "
        "as a real lens and sensor integrate over each pixel (the renderer alone takes one "
        "sample per pixel, so a drone's thin arms come and go); labels to a fraction of a "
        "pixel",
    )
    supersample_prob: float = Field(
        1.0,
        ge=0.0,
        le=1.0,
        description="share of episodes rendered at `supersample`, the others at one sample "
        "a pixel: a model trained on one kind of render loses 8-12 points on the other",
    )
    hfov_deg: float = Field(80.0, ge=20.0, le=150.0, description="camera horizontal FOV")
    negative_fraction: float = Field(0.1, ge=0.0, le=1.0, description="share with no intruder")
    frames_per_episode: int = Field(6, ge=1, description="frames taken per sim episode")
    steps_between: tuple[int, int] = Field(
        (1, 6), description="random-action control steps before each frame (inclusive)"
    )
    min_box_px: float = Field(
        2.0, ge=0.0, description="positives whose label box is smaller on a side are skipped"
    )
    distance_m: Range = Field(
        (3.0, 30.0),
        description="intruder spawn distance (the env spawns at 8-18 m and chases at ~10 m)",
    )
    altitude_m: Range = Field((6.0, 40.0), description="chaser spawn altitude")
    elevation_deg: Range = Field(
        default_factory=_env_spawn_elevation,
        description="the intruder's spawn angle above the chaser's horizontal (the env's "
        "default, `SpawnConfig`'s): near the horizon, against the sky or the far ground",
    )
    below_prob: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="share of episodes that spawn the intruder at `below_elevation_deg` "
        "instead, seen against the near ground as a chaser above it sees it; drawn from "
        "each episode's own seed, so the rest of the data does not depend on it",
    )
    below_elevation_deg: Range = Field(
        (-25.0, -5.0),
        description="spawn angles of those episodes: sinusoidal and random chases hold "
        "the intruder 10 deg or more under the chaser in a third to a half of their frames",
    )
    buildings: tuple[int, int] = Field((0, 12), description="random box buildings (inclusive)")
    texture_prob: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="share of episodes with textured ground and façades "
        "(sim_server.textures); drawn from each episode's own seed, so the rest of "
        "the data does not depend on it",
    )
    textures: TextureConfig = Field(default_factory=TextureConfig)
    action_scale: float = Field(
        0.4, ge=0.0, le=1.0, description="random actions are uniform in [-s, s]^4"
    )
    night_prob: float = Field(0.15, ge=0.0, le=1.0, description="night-like dark exposure")
    night_gain: Range = Field((0.12, 0.4), description="exposure gain of night frames")
    gain: Range = Field((0.7, 1.3), description="exposure gain of day frames")
    contrast: Range = Field((0.75, 1.25))
    gamma: Range = Field((0.7, 1.4))
    fog_prob: float = Field(0.3, ge=0.0, le=1.0, description="share of frames with haze")
    fog_visibility_m: Range = Field(
        (50.0, 500.0), description="haze: distance at which 95 % of the light is fog"
    )
    blur_prob: float = Field(0.3, ge=0.0, le=1.0, description="share with motion blur")
    blur_deg: Range = Field(
        (0.35, 1.15),
        description="motion blur: the angle the camera turns during the exposure (90 deg/s "
        "for 4-13 ms), so its length in pixels grows with the resolution: 2.8-9.2 px at "
        "640 px wide, 0.7-2.3 px at 160",
    )
    noise_sigma: Range = Field((0.0, 6.0), description="Gaussian sensor noise, grey levels")
    jpeg_prob: float = Field(0.3, ge=0.0, le=1.0, description="share re-encoded as JPEG")
    jpeg_quality: tuple[int, int] = Field((30, 90))

    @model_validator(mode="after")
    def _ranges_ordered(self) -> DatasetConfig:
        for name in (
            "steps_between",
            "distance_m",
            "altitude_m",
            "elevation_deg",
            "below_elevation_deg",
            "buildings",
            "night_gain",
            "gain",
            "contrast",
            "gamma",
            "fog_visibility_m",
            "blur_deg",
            "noise_sigma",
            "jpeg_quality",
        ):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: low {lo} exceeds high {hi}")
        if self.steps_between[0] < 1:
            raise ValueError("steps_between: at least one step before each frame")
        lo_d, hi_d = self.distance_m
        if lo_d < 3.0 or hi_d > 200.0:
            raise ValueError("distance_m must lie in [3, 200] (the env's spawn limits)")
        if self.altitude_m[0] < 2.0:
            raise ValueError("altitude_m must be at least 2 m")
        for w, h in self.resolutions:
            CameraConfig(width=w, height=h)  # raises on sizes the camera refuses
        return self

    def counts(self) -> dict[str, int]:
        return {split: getattr(self, split) for split in SPLITS}

    def negative_fraction_of(self, split: str) -> float:
        """The calibration split is all negatives; the others draw ``negative_fraction``."""
        return 1.0 if split in NEGATIVES_ONLY else self.negative_fraction


# ---- labels ---------------------------------------------------------------------------


def yolo_line(box: PixelBox, width: int, height: int) -> str:
    """``0 xc yc w h``, normalised to the image size."""
    x0, y0, x1, y1 = box
    xc, yc = (x0 + x1) / 2.0 / width, (y0 + y1) / 2.0 / height
    bw, bh = (x1 - x0) / width, (y1 - y0) / height
    return f"0 {xc:.6f} {yc:.6f} {bw:.6f} {bh:.6f}"


def swept_box(
    box: PixelBox, length_px: float, angle_deg: float, width: int, height: int
) -> PixelBox:
    """The box ``box`` sweeps along a motion-blur streak, clipped to the image.

    The blur kernel is a streak centred on each pixel (``_motion_kernel``), so the
    exposure smears the drone ``length_px / 2`` either way along ``angle_deg``: the
    smear is what the frame shows and what a person annotating it would box. Unless
    the image's edge clips it, its centre is the unblurred box's, so a policy that
    centres the box sees no change.
    """
    x0, y0, x1, y1 = box
    dx = abs(math.cos(math.radians(angle_deg))) * length_px / 2.0
    dy = abs(math.sin(math.radians(angle_deg))) * length_px / 2.0
    return (
        max(0.0, x0 - dx),
        max(0.0, y0 - dy),
        min(float(width), x1 + dx),
        min(float(height), y1 + dy),
    )


def label_box(record: dict[str, Any], blur_label: BlurLabel) -> PixelBox | None:
    """The label of a frame from its meta record alone: its unblurred box (``sharp_box_px``,
    or ``box_px`` in data written before that field), swept along the blur if asked.

    The generator computes a blurred frame's swept label from the same rounded values
    the record keeps, so a dataset made with ``blur_label="sharp"`` can be relabelled
    from its meta alone and match, byte for byte, what generating it again with
    ``"swept"`` would write.
    """
    sharp = record["sharp_box_px"] if "sharp_box_px" in record else record["box_px"]
    if sharp is None:
        return None
    x0, y0, x1, y1 = (float(v) for v in sharp)
    if blur_label == "sharp" or not record["blur"]:
        return (x0, y0, x1, y1)
    return swept_box(
        (x0, y0, x1, y1),
        record["blur_px"],
        record["blur_angle_deg"],
        record["width"],
        record["height"],
    )


def read_yolo_labels(path: Path | str, width: int, height: int) -> list[PixelBox]:
    """Pixel boxes (x_low, y_low, x_high, y_high) of a YOLO label file."""
    boxes: list[PixelBox] = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        _, xc, yc, bw, bh = (float(v) for v in line.split())
        boxes.append(
            (
                (xc - bw / 2.0) * width,
                (yc - bh / 2.0) * height,
                (xc + bw / 2.0) * width,
                (yc + bh / 2.0) * height,
            )
        )
    return boxes


def data_yaml(out: Path) -> str:
    """The ``data.yaml`` YOLOv5/YOLOv8 read (written by hand: no YAML dependency)."""
    names = ", ".join(f"'{n}'" for n in CLASS_NAMES)
    splits = "".join(f"{split}: images/{split}\n" for split in SPLITS)
    return f"path: {out.resolve()}\n{splits}nc: {len(CLASS_NAMES)}\nnames: [{names}]\n"


# ---- rendering and post-processing ------------------------------------------------------


def _uniform(rng: np.random.Generator, r: Sequence[float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _integer(rng: np.random.Generator, r: Sequence[int]) -> int:
    return int(rng.integers(r[0], r[1] + 1))


def render_scene(
    env: ChaseEnv, rng: np.random.Generator, supersample: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray, PixelBox | None, dict[str, Any]]:
    """RGB, metric depth and sky mask at ``supersample`` times the camera's size, and the
    intruder's pixel box in the camera's pixels, under a random sun."""
    cam = env.camera
    width, height = cam.width * supersample, cam.height * supersample
    pose = cam.pose(env.chaser.read())
    elevation = _uniform(rng, (15.0, 85.0))
    azimuth = _uniform(rng, (-180.0, 180.0))
    el, az = math.radians(elevation), math.radians(azimuth)
    direction = [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
    warmth = _uniform(rng, (-0.15, 0.15))
    colour = [1.0, 1.0 - abs(warmth) * 0.3, 1.0 - warmth]
    ambient = _uniform(rng, (0.4, 0.8))
    diffuse = _uniform(rng, (0.3, 0.7))
    _, _, rgba, depth, seg = p.getCameraImage(
        width,
        height,
        cam.view_matrix(pose),
        cam.projection_matrix,
        lightDirection=direction,
        lightColor=colour,
        lightAmbientCoeff=ambient,
        lightDiffuseCoeff=diffuse,
        lightSpecularCoeff=0.05,
        shadow=0,
        renderer=p.ER_TINY_RENDERER,
        physicsClientId=env.world.client,
    )
    shape = (height, width)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(*shape, 4)[:, :, :3].copy()
    d = np.asarray(depth, dtype=np.float32).reshape(shape)
    metres = FAR_M * NEAR_M / (FAR_M - (FAR_M - NEAR_M) * d)
    segments = np.asarray(seg).reshape(shape)
    sky = segments < 0
    light = {
        "sun_elevation_deg": round(elevation, 2),
        "sun_azimuth_deg": round(azimuth, 2),
        "light_ambient": round(ambient, 3),
        "light_diffuse": round(diffuse, 3),
    }
    box = pixel_box(segments, env.intruder.body)
    if box is not None and supersample > 1:
        box = (
            box[0] / supersample,
            box[1] / supersample,
            box[2] / supersample,
            box[3] / supersample,
        )
    return rgb, metres, sky, box, light


def _sky(rng: np.random.Generator, height: int, width: int) -> tuple[np.ndarray, list[int]]:
    """A vertical sky gradient: a paler horizon under a bluer (or greyer) zenith."""
    zenith = np.array(
        [_uniform(rng, (60, 200)), _uniform(rng, (110, 220)), _uniform(rng, (170, 255))]
    )
    grey = _uniform(rng, (0.0, 1.0)) ** 3  # overcast now and then
    zenith = zenith * (1 - grey) + zenith.mean() * grey
    horizon = zenith + (255 - zenith) * _uniform(rng, (0.2, 0.7))
    t = np.linspace(0.0, 1.0, height)[:, None, None]
    column = zenith * (1 - t) + horizon * t
    return np.broadcast_to(column, (height, width, 3)), [int(v) for v in zenith]


def _motion_kernel(length_px: float, angle_deg: float) -> np.ndarray:
    """A straight streak ``length_px`` long (any length, not only whole pixels).

    Points along the streak are splatted bilinearly, so a 1.4 px streak at 160x120 is
    the same blur as a 5.6 px one at 640x480, not rounded to 1 or 2 px.
    """
    half = length_px / 2.0
    size = 2 * math.ceil(half) + 3
    kernel = np.zeros((size, size), dtype=np.float32)
    c = (size - 1) / 2.0
    dx, dy = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    points = max(8, math.ceil(8 * length_px))
    for k in range(points):  # the midpoints of equal steps: the streak's exact centre
        s = -half + (k + 0.5) * length_px / points
        x, y = c + s * dx, c + s * dy
        x0, y0 = math.floor(x), math.floor(y)
        fx, fy = x - x0, y - y0
        kernel[y0, x0] += (1 - fx) * (1 - fy)
        kernel[y0, x0 + 1] += fx * (1 - fy)
        kernel[y0 + 1, x0] += (1 - fx) * fy
        kernel[y0 + 1, x0 + 1] += fx * fy
    return kernel / kernel.sum()


def camera_effects(
    rgb: np.ndarray,
    metres: np.ndarray,
    sky: np.ndarray,
    rng: np.random.Generator,
    cfg: DatasetConfig,
    supersample: int = 1,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Sky, haze, exposure, blur, noise and JPEG, in the order a camera sees them; the
    scene (sky and haze) at the render's size, the sensor's part at ``supersample``
    times less."""
    h, w = sky.shape
    img: np.ndarray = rgb.astype(np.float32)
    gradient, zenith = _sky(rng, h, w)
    img[sky] = gradient[sky]
    meta: dict[str, Any] = {"sky_zenith_rgb": zenith}

    fog = bool(rng.random() < cfg.fog_prob)
    visibility = _uniform(rng, cfg.fog_visibility_m)
    if fog:
        density = 3.0 / visibility  # exp(-3) ~ 5 % of the light left at the visibility
        amount = 1.0 - np.exp(-density * np.minimum(metres, FAR_M))[:, :, None]
        fog_rgb = np.array([_uniform(rng, (170, 230))] * 3) + rng.uniform(-10, 10, 3)
        img = img * (1.0 - amount) + fog_rgb * amount
    meta["fog"] = fog
    meta["fog_visibility_m"] = round(visibility, 1) if fog else None
    if supersample > 1:  # the light reaching each pixel: the mean over its area
        h, w = h // supersample, w // supersample
        img = cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)

    night = bool(rng.random() < cfg.night_prob)
    gain = _uniform(rng, cfg.night_gain if night else cfg.gain)
    contrast = _uniform(rng, cfg.contrast)
    gamma = _uniform(rng, cfg.gamma)
    x = np.clip(img / 255.0, 0.0, 1.0)
    x = np.clip((x - 0.5) * contrast + 0.5, 0.0, 1.0) ** gamma * gain
    if night:
        x = x * np.array([0.8, 0.9, 1.1])  # a bluish cast
    img = x * 255.0
    meta.update(
        night=night, gain=round(gain, 3), contrast=round(contrast, 3), gamma=round(gamma, 3)
    )

    blur = bool(rng.random() < cfg.blur_prob)
    length = _uniform(rng, cfg.blur_deg) / cfg.hfov_deg * w
    angle = _uniform(rng, (0.0, 180.0))
    if blur:
        img = cv2.filter2D(img.astype(np.float32), -1, _motion_kernel(length, angle))
    meta["blur"] = blur
    meta["blur_px"] = round(length, 2) if blur else 0.0
    meta["blur_angle_deg"] = round(angle, 1) if blur else None

    sigma = _uniform(rng, cfg.noise_sigma)
    img = img + rng.normal(0.0, 1.0, img.shape) * sigma
    meta["noise_sigma"] = round(sigma, 2)
    out: np.ndarray = np.clip(np.rint(img), 0, 255).astype(np.uint8)

    jpeg = bool(rng.random() < cfg.jpeg_prob)
    quality = _integer(rng, cfg.jpeg_quality)
    if jpeg:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
        decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if ok else None
        if decoded is None:
            raise RuntimeError("JPEG round trip failed")
        out = decoded
    meta["jpeg_quality"] = quality if jpeg else None
    return out, meta


# ---- episodes ------------------------------------------------------------------------------


TEXTURE_STREAM = 1
"""An episode's textures draw from ``[episode_seed, TEXTURE_STREAM]``, not from the split's
stream: the same episodes, and so the same frames, with textures on or off."""


SUPERSAMPLE_STREAM = 2
"""Whether an episode is supersampled draws from ``[episode_seed, SUPERSAMPLE_STREAM]``,
not from the split's stream: at a share of 0 the frames are those of one sample a pixel."""


BELOW_STREAM = 3
"""Whether an episode spawns the intruder below the chaser draws from ``[episode_seed,
BELOW_STREAM]``: at a share of 0 the frames are those rendered before the option."""


def _new_episode(
    env: ChaseEnv, rng: np.random.Generator, cfg: DatasetConfig, bank: TextureBank | None
) -> dict[str, Any]:
    """Reset ``env`` with a random spawn distance, altitude, buildings, colours and
    (in ``cfg.texture_prob`` of the episodes, from ``bank``) textures; with
    ``cfg.supersample`` over 1, the factor this episode is rendered at."""
    distance = _uniform(rng, cfg.distance_m)
    altitude = _uniform(rng, cfg.altitude_m)
    buildings = _integer(rng, cfg.buildings)
    bearing = _uniform(rng, (0.0, 30.0))
    seed = int(rng.integers(2**31))
    below = bool(np.random.default_rng([seed, BELOW_STREAM]).random() < cfg.below_prob)
    low, high = cfg.below_elevation_deg if below else cfg.elevation_deg
    spawn = SpawnConfig(
        min_distance_m=distance,
        max_distance_m=distance,
        min_altitude_m=altitude,
        max_altitude_m=altitude,
        max_bearing_deg=bearing,
        min_elevation_deg=low,
        max_elevation_deg=high,
    )
    env.config = env.config.model_copy(update={"spawn": spawn, "buildings": buildings})
    env.reset(seed=seed)
    c = env.world.client
    ground = [_uniform(rng, r) for r in ((0.2, 0.6), (0.25, 0.6), (0.15, 0.5))]
    p.changeVisualShape(env.world.ground, -1, rgbaColor=[*ground, 1.0], physicsClientId=c)
    walls: list[tuple[float, float, float]] = []
    for body in env.world.buildings:
        tone = _uniform(rng, (0.3, 0.85))
        tint = rng.uniform(-0.08, 0.08, 3)
        r, g, b = (float(np.clip(tone + t, 0.0, 1.0)) for t in tint)
        walls.append((r, g, b))
        p.changeVisualShape(body, -1, rgbaColor=[r, g, b, 1.0], physicsClientId=c)
    textures: dict[str, Any] = {}
    texture_rng = np.random.default_rng([seed, TEXTURE_STREAM])
    if bank is not None and texture_rng.random() < cfg.texture_prob:
        x, y, _ = env.chaser.read().position
        ground_rgb = (ground[0], ground[1], ground[2])
        textures = bank.texture_world(env.world, texture_rng, (x, y), ground_rgb, walls)
    return {
        "episode_seed": seed,
        "spawn_distance_m": round(distance, 2),
        "buildings": buildings,
        "ground_rgb": [int(v * 255) for v in ground],
        "textured": bool(textures),
        **({"below": below} if cfg.below_prob > 0 else {}),
        **textures,
        **({"supersample": _episode_supersample(seed, cfg)} if cfg.supersample > 1 else {}),
    }


def _episode_supersample(episode_seed: int, cfg: DatasetConfig) -> int:
    drawn = np.random.default_rng([episode_seed, SUPERSAMPLE_STREAM]).random()
    return cfg.supersample if drawn < cfg.supersample_prob else 1


def hide_intruder(env: ChaseEnv) -> None:
    """Park the intruder under the ground, out of every view; the episode is spent after."""
    pos = env.chaser.read().position
    p.resetBasePositionAndOrientation(
        env.intruder.body,
        (pos[0], pos[1], HIDDEN_Z_M),
        (0.0, 0.0, 0.0, 1.0),
        physicsClientId=env.world.client,
    )


def _make_envs(cfg: DatasetConfig) -> dict[tuple[int, int], ChaseEnv]:
    return {
        (w, h): ChaseEnv(
            EnvConfig(camera=CameraConfig(width=w, height=h, hfov_deg=cfg.hfov_deg), seed=0)
        )
        for w, h in cfg.resolutions
    }


def _attitude_deg(env: ChaseEnv) -> tuple[float, float]:
    r = env.chaser.read().rotation
    roll = math.degrees(math.atan2(r[7], r[8]))
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -r[6]))))
    return round(roll, 2), round(pitch, 2)


FrameObserver = Callable[[ChaseEnv, Mapping[str, Any], int, dict[str, Any]], None]
"""Called after each frame with a drone is written: the env as it rendered the frame, the
split stream's state just before the render, the supersampling factor and the frame's
record. ``detector_service.ceiling`` renders the frame's twin without the drone from them;
an observer must leave the env as it found it, so the split comes out the same."""


def _generate_split(
    split: str,
    count: int,
    rng: np.random.Generator,
    envs: dict[tuple[int, int], ChaseEnv],
    cfg: DatasetConfig,
    bank: TextureBank | None,
    observe: FrameObserver | None = None,
) -> dict[str, int]:
    # Written beside the old split and swapped in when whole: a split written again
    # keeps no frame of a larger old count, and an interrupted run leaves the old one.
    final = _split_paths(cfg.out, split)
    staged = _split_paths(cfg.out, split, PARTIAL_SUFFIX)
    _remove(staged)
    images, labels, meta_path = staged
    images.mkdir(parents=True)
    labels.mkdir(parents=True)
    meta_path.parent.mkdir(parents=True, exist_ok=True)
    resolutions = list(envs)
    negative_fraction = cfg.negative_fraction_of(split)
    written = negatives = attempts = 0
    # Drawn once per image, kept over skipped frames, so skips do not bias the share.
    pending: bool | None = None
    with meta_path.open("w") as meta_file:
        while written < count:
            res = resolutions[int(rng.integers(len(resolutions)))]
            env = envs[res]
            episode = _new_episode(env, rng, cfg, bank)
            factor = int(episode.get("supersample", 1))
            for _ in range(cfg.frames_per_episode):
                if written >= count:
                    break
                attempts += 1
                if attempts > 100 * max(count, 1):
                    raise RuntimeError(f"{split}: too few usable frames; widen the ranges")
                if pending is None:
                    pending = bool(rng.random() < negative_fraction)
                want_negative = pending
                info: dict[str, Any] = {}
                for _ in range(_integer(rng, cfg.steps_between)):
                    action = rng.uniform(-cfg.action_scale, cfg.action_scale, 4)
                    _, _, terminated, truncated, info = env.step(action)
                    if terminated or truncated:
                        break
                if env.needs_reset:
                    break
                hull = env.true_box_px
                distance = float(info["distance_m"])
                hidden = False
                before_render: Mapping[str, Any] | None = None
                if want_negative:
                    reason = "occluded" if info["occluded"] else "out_of_view"
                    if hull is not None:
                        hide_intruder(env)
                        reason, hidden = "removed", True
                    rgb, metres, sky, pixels, light = render_scene(env, rng, factor)
                    if pixels is not None:
                        # The ray test said hidden, yet some pixels show: hide it wholly.
                        hide_intruder(env)
                        reason, hidden = "removed", True
                        rgb, metres, sky, pixels, light = render_scene(env, rng, factor)
                    box = hull = None
                else:
                    if hull is None:
                        continue
                    if observe is not None:
                        before_render = rng.bit_generator.state
                    rgb, metres, sky, pixels, light = render_scene(env, rng, factor)
                    box = pixels if cfg.label == "pixels" else hull
                    if box is None or min(box[2] - box[0], box[3] - box[1]) < cfg.min_box_px:
                        continue
                    reason = None
                image, conditions = camera_effects(rgb, metres, sky, rng, cfg, factor)
                name = f"{written:06d}"
                cv2.imwrite(str(images / f"{name}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
                w, h = res
                sharp = None if box is None else [round(v, 3) for v in box]
                if sharp is not None and conditions["blur"] and cfg.blur_label == "swept":
                    # from the values the record keeps, as label_box computes it from them
                    x0, y0, x1, y1 = sharp
                    length, angle = conditions["blur_px"], conditions["blur_angle_deg"]
                    box = swept_box((x0, y0, x1, y1), length, angle, w, h)
                label = "" if box is None else yolo_line(box, w, h) + "\n"
                (labels / f"{name}.txt").write_text(label)
                roll, pitch = _attitude_deg(env)
                record = {
                    "image": f"images/{split}/{name}.png",
                    "width": w,
                    "height": h,
                    "positive": box is not None,
                    "negative_reason": reason,
                    "box_px": None if box is None else [round(v, 3) for v in box],
                    "sharp_box_px": sharp,
                    "hull_box_px": None if hull is None else [round(v, 3) for v in hull],
                    "label": cfg.label,
                    "blur_label": cfg.blur_label,
                    "distance_m": None if hidden else round(distance, 3),
                    "scenario": env.scenario.value,
                    "step": env.step_count,
                    "chaser_roll_deg": roll,
                    "chaser_pitch_deg": pitch,
                    **episode,
                    **light,
                    **conditions,
                }
                meta_file.write(json.dumps(record, sort_keys=True) + "\n")
                if observe is not None and before_render is not None and box is not None:
                    observe(env, before_render, factor, record)
                written += 1
                negatives += box is None
                pending = None
                if hidden:
                    break
    _remove(final)
    for path, target in zip(staged, final, strict=True):
        path.rename(target)
    return {"images": written, "negatives": negatives}


def _split_paths(out: Path, split: str, suffix: str = "") -> tuple[Path, Path, Path]:
    """A split's image folder, label folder and meta file (``suffix``: while written)."""
    return (
        out / "images" / f"{split}{suffix}",
        out / "labels" / f"{split}{suffix}",
        out / "meta" / f"{split}.jsonl{suffix}",
    )


def _remove(paths: Sequence[Path]) -> None:
    for path in paths:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def generate(
    config: DatasetConfig,
    only: Sequence[str] | None = None,
    observe: FrameObserver | None = None,
) -> dict[str, Any]:
    """Write the dataset of ``config``; returns counts per split and the time taken.

    ``only`` names the splits to (re)write into an existing dataset, for instance a
    calibration split added to data that took half an hour to render. Every split
    draws from its own stream, so they come out as a whole run would write them; the
    rest of the config must therefore be the existing dataset's (``DatasetConfigError``
    otherwise). The other splits' counts are the dataset's own, whatever ``config``
    says, and ``dataset.json`` gets each split's new count as it is swapped in.
    ``observe`` is called after every frame with a drone (``FrameObserver``).
    """
    names = list(dict.fromkeys(SPLITS if only is None else only))
    unknown = sorted(set(names) - set(SPLITS))
    if unknown or not names:
        named = f"unknown split(s) {unknown}" if unknown else "no split named"
        raise DatasetConfigError(f"only: {named}; the splits are {', '.join(SPLITS)}")
    # What dataset.json says is on disk, kept true split by split: an interrupted run
    # leaves a record of the splits it swapped in, not of those it meant to write.
    if only is None:
        recorded = None  # a whole run replaces every split: until it ends, no one config
        (config.out / CONFIG_FILE).unlink(missing_ok=True)
        (config.out / DIGESTS_FILE).unlink(missing_ok=True)
    else:
        recorded = _existing_config(config)
        config = recorded.model_copy(update={split: getattr(config, split) for split in names})
    config.out.mkdir(parents=True, exist_ok=True)
    envs = _make_envs(config)
    start = time.perf_counter()
    splits: dict[str, dict[str, int]] = {}
    digests: dict[str, dict[str, Any]] = {}
    scratch = (
        tempfile.TemporaryDirectory(prefix="chaser-textures-") if config.texture_prob else None
    )
    try:
        bank = None
        if scratch is not None:
            bank_rng = np.random.default_rng([config.seed, BANK_STREAM])
            bank = TextureBank(Path(scratch.name), bank_rng, config.textures)
        for split in names:
            rng = np.random.default_rng([config.seed, SPLIT_STREAMS[split]])
            count = config.counts()[split]
            splits[split] = _generate_split(split, count, rng, envs, config, bank, observe)
            if recorded is not None:
                recorded = recorded.model_copy(update={split: count})
                digests = _write_config(recorded)
    finally:
        for env in envs.values():
            env.close()
        if scratch is not None:
            scratch.cleanup()
    elapsed = time.perf_counter() - start
    if recorded is None:
        digests = _write_config(config)
    total = sum(s["images"] for s in splits.values())
    return {
        "out": str(config.out),
        "seed": config.seed,
        "splits": splits,
        "seconds": round(elapsed, 3),
        "images_per_s": round(total / elapsed, 2) if elapsed > 0 else None,
        "digests": digests,
    }


def split_digest(out: Path, split: str) -> dict[str, Any]:
    """A split's frame count and two SHA-256 digests: of its records (the meta file and
    every label file, each with its name) and of its image files.

    The records follow from the seed through the scenes, the physics and the renderer's
    mask; the images also from the rasteriser's arithmetic and the PNG and JPEG
    encoders, so they are the first to differ under other library versions.
    """
    images, labels, meta = _split_paths(out, split)
    records, pictures = hashlib.sha256(meta.read_bytes()), hashlib.sha256()
    for digest, folder in ((records, labels), (pictures, images)):
        for path in sorted(folder.iterdir()):
            content = path.read_bytes()
            digest.update(f"{path.name}\0{len(content)}\0".encode() + content)
    frames = sum(1 for line in meta.read_text().splitlines() if line.strip())
    return {
        "frames": frames,
        "records_sha256": records.hexdigest(),
        "images_sha256": pictures.hexdigest(),
    }


def _write_config(config: DatasetConfig) -> dict[str, dict[str, Any]]:
    """``dataset.json``, ``data.yaml`` and ``digests.json`` for the splits ``config``
    counts; returns the digests."""
    (config.out / "data.yaml").write_text(data_yaml(config.out))
    (config.out / CONFIG_FILE).write_text(config.model_dump_json(indent=2) + "\n")
    digests = {
        split: split_digest(config.out, split)
        for split, count in config.counts().items()
        if count > 0
    }
    (config.out / DIGESTS_FILE).write_text(json.dumps(digests, indent=2) + "\n")
    return digests


def _existing_config(config: DatasetConfig) -> DatasetConfig:
    """The config of the dataset in ``config.out``, its own counts included; raises
    unless every option but the splits' counts is ``config``'s."""
    path = config.out / CONFIG_FILE
    if not path.is_file():
        raise DatasetConfigError(f"{path}: missing; only adds splits to an existing dataset")
    existing = DatasetConfig.model_validate_json(path.read_text()).model_copy(
        update={"out": config.out}
    )
    ours, theirs = config.model_dump(mode="json"), existing.model_dump(mode="json")
    differing = sorted(name for name in ours if name not in SPLITS and ours[name] != theirs[name])
    if differing:
        raise DatasetConfigError(
            f"{path}: was generated with other {', '.join(differing)}; "
            "give the same options, or write a new dataset"
        )
    return existing


def _resolution(text: str) -> tuple[int, int]:
    w, _, h = text.strip().lower().partition("x")
    if not (w.isdigit() and h.isdigit()):
        raise ValueError(f"resolutions: {text!r} is not WIDTHxHEIGHT, e.g. 320x240")
    return int(w), int(h)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``chaser detector dataset`` (and ``python -m detector_service.dataset``)."""
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--train", type=int, default=1000)
    parser.add_argument("--val", type=int, default=200)
    parser.add_argument("--test", type=int, default=200)
    parser.add_argument(
        "--calib",
        type=int,
        default=0,
        help="frames without an intruder, on which the model card sets the threshold",
    )
    parser.add_argument(
        "--only",
        help="comma-separated splits to (re)write into an existing dataset of the same "
        "options, e.g. --only calib --calib 4000 to add a calibration split (the other "
        "splits' counts are the dataset's own)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--resolutions",
        default="640x480,320x240,160x120",
        help="comma-separated WIDTHxHEIGHT, one drawn per episode",
    )
    parser.add_argument("--negative-fraction", type=float, default=0.1)
    parser.add_argument(
        "--below-prob",
        type=float,
        default=0.0,
        help="share of episodes with the intruder spawned 5-25 deg under the chaser, "
        "against the near ground (default 0)",
    )
    parser.add_argument(
        "--texture-prob",
        type=float,
        default=DatasetConfig.model_fields["texture_prob"].default,
        help="share of episodes with textured ground and buildings",
    )
    parser.add_argument(
        "--blur-label",
        choices=("swept", "sharp"),
        default=DatasetConfig.model_fields["blur_label"].default,
        help="label of a motion-blurred frame: the box the drone sweeps in the exposure, "
        "or its unblurred box",
    )
    parser.add_argument(
        "--supersample",
        type=int,
        default=DatasetConfig.model_fields["supersample"].default,
        help="render at N times the width and height and average down (anti-aliasing; "
        "the renderer's time grows as N squared)",
    )
    parser.add_argument(
        "--supersample-prob",
        type=float,
        default=DatasetConfig.model_fields["supersample_prob"].default,
        help="share of episodes supersampled; the others at one sample a pixel",
    )
    parser.add_argument(
        "--label",
        choices=("pixels", "hull"),
        default="pixels",
        help="label box: the intruder's rendered pixels, or the oracle's hull projection",
    )


def _config_of(args: argparse.Namespace) -> DatasetConfig:
    return DatasetConfig(
        out=args.out,
        train=args.train,
        val=args.val,
        test=args.test,
        calib=args.calib,
        seed=args.seed,
        resolutions=[_resolution(r) for r in args.resolutions.split(",") if r],
        negative_fraction=args.negative_fraction,
        below_prob=args.below_prob,
        texture_prob=args.texture_prob,
        label=args.label,
        blur_label=args.blur_label,
        supersample=args.supersample,
        supersample_prob=args.supersample_prob,
    )


def run(args: argparse.Namespace) -> int:
    try:
        config = _config_of(args)
    except ValueError as exc:  # pydantic's ValidationError among them
        print(f"chaser detector dataset: {exc}", file=sys.stderr)
        return 2
    only = None if args.only is None else [n.strip() for n in args.only.split(",") if n.strip()]
    try:
        summary = generate(config, only)
    except DatasetConfigError as exc:
        print(f"chaser detector dataset: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m detector_service.dataset", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
