"""Procedural textures: the noise, the images, real renders, and the sim's textured scenery."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from shared_schemas.config import CameraConfig, EnvConfig
from sim_server.env import ChaseEnv
from sim_server.textures import (
    NEUTRAL_LEVEL,
    TextureBank,
    TextureConfig,
    facade_texture,
    fractal_noise,
    ground_texture,
)


def spectral_slope(field: np.ndarray) -> float:
    """The log-log slope of the radially averaged power spectrum (mid frequencies)."""
    size = field.shape[0]
    power = np.abs(np.fft.fft2(field)) ** 2
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(size), np.fft.fftfreq(size)))
    edges = np.geomspace(4 / size, 0.4, 12)
    centres, means = [], []
    for lo, hi in itertools.pairwise(edges):
        ring = (f >= lo) & (f < hi)
        centres.append(np.sqrt(lo * hi))
        means.append(power[ring].mean())
    return float(np.polyfit(np.log(centres), np.log(means), 1)[0])


@pytest.mark.parametrize("beta", [1.5, 3.0])
def test_fractal_noise_is_normalised_seamless_and_of_its_slope(beta: float) -> None:
    field = fractal_noise(np.random.default_rng(0), 128, beta)
    assert abs(float(field.mean())) < 1e-9
    assert float(field.std()) == pytest.approx(1.0)
    # Seamless: across the wrap the field steps no more than between any two rows.
    wrap = float(np.mean((field[0] - field[-1]) ** 2))
    inside = float(np.mean((field[1:] - field[:-1]) ** 2))
    assert wrap < 2.0 * inside
    assert spectral_slope(field) == pytest.approx(-beta, abs=0.35)


def test_ground_texture_is_neutral_grey_with_texture() -> None:
    cfg = TextureConfig()
    a = ground_texture(np.random.default_rng(1), cfg)
    b = ground_texture(np.random.default_rng(2), cfg)
    assert a.shape == (256, 256, 3) and a.dtype == np.uint8
    assert float(a.mean()) == pytest.approx(NEUTRAL_LEVEL * 255, abs=15)
    assert float(a.std()) > 5.0  # brightness swings of 8-35 %
    assert not np.array_equal(a, b)


def test_facade_texture_draws_its_window_grid() -> None:
    cfg = TextureConfig(window_rows=(4, 4), window_cols=(3, 3), window_tone=(0.3, 0.3))
    image = facade_texture(np.random.default_rng(0), cfg)
    wall = round(NEUTRAL_LEVEL * 255)
    windows = (image.mean(axis=2) < wall - 40).astype(np.uint8)
    count, _ = cv2.connectedComponents(windows)
    assert count - 1 == 12  # the background is component 0
    assert int(np.median(image)) == pytest.approx(wall, abs=1)


def test_texture_config_refuses_unordered_ranges() -> None:
    with pytest.raises(ValidationError, match="tile_m"):
        TextureConfig(tile_m=(80.0, 15.0))
    with pytest.raises(ValidationError, match="window_rows"):
        TextureConfig(window_rows=(0, 4))


def ground_pixels(frame: np.ndarray) -> np.ndarray:
    """The frame's bottom quarter, which the chaser's camera sees as ground at spawn."""
    return frame[-frame.shape[0] // 4 :].reshape(-1, 3).astype(np.float64)


def test_bank_textures_render_tinted_and_again_after_a_reset(tmp_path: Path) -> None:
    env = ChaseEnv(EnvConfig(camera=CameraConfig(width=160, height=120), seed=0, buildings=0))
    bank = TextureBank(tmp_path, np.random.default_rng(0), TextureConfig(), count=2)
    try:
        env.reset(seed=5)
        plain = env.frame()
        green = (0.25, 0.5, 0.2)
        meta = bank.texture_world(env.world, np.random.default_rng(0), (0.0, 0.0), green, [])
        textured = env.frame()
        assert meta["texture_ground"] in (0, 1) and meta["texture_facades"] == []
        assert ground_pixels(textured).std(axis=0).min() > ground_pixels(plain).std(axis=0).max()
        r, g, b = ground_pixels(textured).mean(axis=0)
        assert g > 1.5 * r and g > 1.5 * b
        # A reset drops the scene's textures; the bank's files load again (PyBullet
        # caches them by path) and a new tint shows.
        env.reset(seed=5)
        assert np.array_equal(env.frame(), plain)
        bank.texture_world(env.world, np.random.default_rng(0), (0.0, 0.0), (0.6, 0.3, 0.25), [])
        r, g, b = ground_pixels(env.frame()).mean(axis=0)
        assert r > 1.5 * g and r > 1.5 * b
    finally:
        env.close()


def test_textured_scenery_changes_the_frames_and_nothing_else() -> None:
    """``scenery: textured`` draws from a child of the episode's stream, so the same seed
    flies the same episodes as a plain env; only the rendered frames differ."""
    camera = CameraConfig(width=160, height=120)
    plain = ChaseEnv(EnvConfig(camera=camera, seed=3, buildings=4))
    textured = ChaseEnv(EnvConfig(camera=camera, seed=3, buildings=4, scenery="textured"))
    again = ChaseEnv(EnvConfig(camera=camera, seed=3, buildings=4, scenery="textured"))
    envs = (plain, textured, again)
    action = np.array([0.3, 0.1, 0.0, 0.2], dtype=np.float32)
    try:
        for episode in range(2):  # the second episode: reset without a seed
            states = [env.reset()[0] for env in envs]
            assert all(np.array_equal(states[0], s) for s in states[1:]), episode
            frames = [env.frame() for env in envs]
            assert np.array_equal(frames[1], frames[2])  # the env's seed fixes the textures
            assert ground_pixels(frames[1]).std(axis=0).min() > 5.0
            assert ground_pixels(frames[0]).std(axis=0).max() < 1.0
            for _ in range(5):
                steps = [env.step(action) for env in envs]
                assert all(np.array_equal(steps[0][0], s[0]) for s in steps[1:])
                assert steps[0][1] == steps[1][1]  # the reward
    finally:
        for env in envs:
            env.close()


def test_env_config_refuses_an_unknown_scenery() -> None:
    with pytest.raises(ValidationError, match="scenery"):
        EnvConfig.model_validate({"scenery": "grass"})
