"""Procedural ground and façade textures: the detector's data and the sim's textured scenery.

Why: flat-coloured ground and walls teach a detector that anything with an edge is a
drone, and a policy flown on a detector's boxes over flat ground never meets the false
alarms that real ground gives. Real ground has grass, soil, fields and roads at every
scale, and buildings have windows: clutter of the drone's own size that the detector
has to learn to ignore. The textures here are drawn, not downloaded (the project ships
no third-party images), from a seeded generator:

* **ground**: fractal noise (white noise shaped to a power spectrum of 1/f^beta, so
  periodic and therefore seamless when tiled) in brightness and in patches of a second
  colour, tiled every ``tile_m`` metres on a visual-only quad over the sim's ground
  (the physics keeps its own plane);
* **façades**: a grid of darker (or lit) windows on a wall, stretched over every face
  of a building's box.

Both are drawn grey (neutral) into a bank once per generator (or, for the sim's
``scenery: textured`` envs, once per process: ``scenery_bank``) and tinted per episode
with the episode's ground and building colours (PyBullet multiplies a texture by the
shape's colour). A bank, not a texture per episode, because PyBullet keeps every
image file it ever loaded in a cache keyed by the file's path, and loading a texture
is needed again after every reset (a reset drops the scene's textures): the bank's
files load from that cache, and its memory stays bounded.

PyBullet's TinyRenderer samples textures at the nearest texel without mip-maps, so
fine detail far away turns into sparkle. The noise is drawn at 1/4 of the texture's
size and upsampled, so no feature is smaller than a few texels.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet as p
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim_server.world import World

GROUND_TEXTURE_PX = 256
FACADE_TEXTURE_PX = 128
QUAD_HALF_SIZE_M = 1500.0
"""The textured ground's half side: past it the sim's plain ground shows, near the
horizon, where haze and distance leave little to see."""
QUAD_HEIGHT_M = 0.05
"""Above the sim's ground (its top is at z = 0), so the two never fight for a pixel."""


class TextureConfig(BaseModel):
    """How widely the textures vary: each range is drawn uniformly, once per texture of
    the bank, except ``tile_m``, drawn per episode."""

    model_config = ConfigDict(extra="forbid")

    tile_m: tuple[float, float] = Field(
        (15.0, 80.0), description="ground: metres one texture tile spans"
    )
    beta: tuple[float, float] = Field(
        (1.5, 3.0), description="ground: spectral slope (higher: smoother)"
    )
    luminance: tuple[float, float] = Field(
        (0.08, 0.35), description="ground: relative brightness swing"
    )
    second_colour: tuple[float, float] = Field(
        (0.0, 0.6), description="ground: how far patches move toward a second colour"
    )
    window_rows: tuple[int, int] = Field((3, 12), description="façades (inclusive)")
    window_cols: tuple[int, int] = Field((2, 8), description="façades (inclusive)")
    window_fill: tuple[float, float] = Field(
        (0.35, 0.75), description="share of a grid cell a window takes"
    )
    window_tone: tuple[float, float] = Field(
        (0.25, 1.4), description="window brightness against the wall's (over 1: lit)"
    )

    @model_validator(mode="after")
    def _ranges_ordered(self) -> TextureConfig:
        for name in type(self).model_fields:
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: low {lo} exceeds high {hi}")
        if self.tile_m[0] <= 0.0 or self.window_rows[0] < 1 or self.window_cols[0] < 1:
            raise ValueError("tile_m must be positive, window_rows and window_cols at least 1")
        return self


def fractal_noise(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """A ``size`` x ``size`` periodic field of zero mean and unit deviation, power ∝ 1/f^beta."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    frequency = np.hypot(fx, fy)
    frequency[0, 0] = 1.0
    spectrum = np.fft.rfft2(white) / frequency ** (beta / 2.0)
    spectrum[0, 0] = 0.0
    field = np.fft.irfft2(spectrum, s=(size, size))
    return field / max(float(field.std()), 1e-9)


def _smooth_noise(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """``fractal_noise`` drawn at a quarter of ``size`` and upsampled, still seamless."""
    small = fractal_noise(rng, size // 4, beta)
    tiled = np.tile(small, (3, 3))  # cubic upsampling of the middle copy sees its wrap
    big = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
    return big[size : 2 * size, size : 2 * size]


NEUTRAL_LEVEL = 0.7
"""The grey the bank's textures average: room above it for bright patches and lit
windows, since a tint (a shape colour) cannot go past 1."""


def ground_texture(rng: np.random.Generator, cfg: TextureConfig) -> np.ndarray:
    """A neutral RGB uint8 ground tile: brightness noise and patches of another hue."""
    size = GROUND_TEXTURE_PX
    beta = float(rng.uniform(*cfg.beta))
    swing = float(rng.uniform(*cfg.luminance))
    mix = float(rng.uniform(*cfg.second_colour))
    hue = rng.uniform(0.7, 1.3, 3)  # soil, dry grass or gravel against the ground's colour
    shade = 1.0 + swing * _smooth_noise(rng, size, beta)
    patches = np.clip(0.5 + 0.5 * _smooth_noise(rng, size, beta + 0.5), 0.0, 1.0) * mix
    colour = 1.0 + patches[..., None] * (hue - 1.0)
    image = np.clip(NEUTRAL_LEVEL * colour * shade[..., None], 0.0, 1.0)
    return (image * 255.0 + 0.5).astype(np.uint8)


def facade_texture(rng: np.random.Generator, cfg: TextureConfig) -> np.ndarray:
    """A neutral RGB uint8 wall with a grid of windows, darker or lit."""
    size = FACADE_TEXTURE_PX
    rows = int(rng.integers(cfg.window_rows[0], cfg.window_rows[1] + 1))
    cols = int(rng.integers(cfg.window_cols[0], cfg.window_cols[1] + 1))
    fill = float(rng.uniform(*cfg.window_fill))
    glass = np.clip(NEUTRAL_LEVEL * rng.uniform(*cfg.window_tone) * rng.uniform(0.9, 1.1, 3), 0, 1)
    image = np.full((size, size, 3), NEUTRAL_LEVEL)
    cell_h, cell_w = size / rows, size / cols
    margin_h, margin_w = cell_h * (1 - fill) / 2, cell_w * (1 - fill) / 2
    for r in range(rows):
        for c in range(cols):
            y0, y1 = round(r * cell_h + margin_h), round((r + 1) * cell_h - margin_h)
            x0, x1 = round(c * cell_w + margin_w), round((c + 1) * cell_w - margin_w)
            image[y0 : max(y1, y0 + 1), x0 : max(x1, x0 + 1)] = glass
    return (image * 255.0 + 0.5).astype(np.uint8)


def _tint(rgb: tuple[float, float, float]) -> list[float]:
    """The shape colour that turns a neutral texture's average into ``rgb`` (0..1)."""
    return [min(1.0, v / NEUTRAL_LEVEL) for v in rgb] + [1.0]


class TextureBank:
    """``count`` neutral ground and ``count`` façade textures, drawn once and written to
    ``folder``, the files PyBullet loads them from after every reset."""

    def __init__(
        self, folder: Path, rng: np.random.Generator, cfg: TextureConfig, count: int = 32
    ) -> None:
        self.cfg = cfg
        folder.mkdir(parents=True, exist_ok=True)
        self.grounds = [
            self._write(folder / f"ground{i:03d}.png", ground_texture(rng, cfg))
            for i in range(count)
        ]
        self.facades = [
            self._write(folder / f"facade{i:03d}.png", facade_texture(rng, cfg))
            for i in range(count)
        ]

    @staticmethod
    def _write(path: Path, image: np.ndarray) -> Path:
        if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write the texture {path}")
        return path

    @staticmethod
    def load(client: int, path: Path) -> int:
        texture = p.loadTexture(str(path), physicsClientId=client)
        if texture < 0:
            raise RuntimeError(f"PyBullet could not load the texture {path}")
        return int(texture)

    def texture_world(
        self,
        world: World,
        rng: np.random.Generator,
        around: tuple[float, float],
        ground_rgb: tuple[float, float, float],
        building_rgbs: list[tuple[float, float, float]],
    ) -> dict[str, Any]:
        """Texture ``world``'s ground (a quad centred on ``around``) and buildings; returns
        what was drawn, for a frame's meta.

        Call it after the ``World.build`` that made the scene: the next build removes it
        all. The quad is visual only, so physics and line-of-sight rays never meet it.
        """
        c = world.client
        ground_index = int(rng.integers(len(self.grounds)))
        tile = float(rng.uniform(*self.cfg.tile_m))
        repeats = 2.0 * QUAD_HALF_SIZE_M / tile
        h, z = QUAD_HALF_SIZE_M, QUAD_HEIGHT_M
        quad = p.createVisualShape(
            p.GEOM_MESH,
            vertices=[[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]],
            indices=[0, 1, 2, 0, 2, 3],
            uvs=[[0.0, 0.0], [repeats, 0.0], [repeats, repeats], [0.0, repeats]],
            normals=[[0.0, 0.0, 1.0]] * 4,
            physicsClientId=c,
        )
        ground = p.createMultiBody(
            0.0, -1, quad, basePosition=(around[0], around[1], 0.0), physicsClientId=c
        )
        p.changeVisualShape(
            ground,
            -1,
            textureUniqueId=self.load(c, self.grounds[ground_index]),
            rgbaColor=_tint(ground_rgb),
            physicsClientId=c,
        )
        facades = []
        for body, rgb in zip(world.buildings, building_rgbs, strict=True):
            facades.append(int(rng.integers(len(self.facades))))
            texture = self.load(c, self.facades[facades[-1]])
            p.changeVisualShape(
                body, -1, textureUniqueId=texture, rgbaColor=_tint(rgb), physicsClientId=c
            )
        return {
            "texture_ground": ground_index,
            "texture_tile_m": round(tile, 2),
            "texture_facades": facades,
        }


SCENERY_BANK_SEED = 0
"""The seed of the sim's bank: every sim process draws the same 32 + 32 textures, so an
env's seed alone fixes what its episodes look like, on any server."""

_scenery_lock = threading.Lock()


def scenery_bank() -> TextureBank:
    """The process's bank for ``scenery: textured`` envs, drawn on first use (about a
    second) into a temporary folder that is removed when the process exits. Locked, so
    envs created at once on a server's threads share one bank."""
    with _scenery_lock:
        return _draw_scenery_bank()


@functools.cache
def _draw_scenery_bank() -> TextureBank:
    folder = Path(tempfile.mkdtemp(prefix="chaser-scenery-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return TextureBank(folder, np.random.default_rng(SCENERY_BANK_SEED), TextureConfig())
