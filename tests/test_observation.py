"""Observation sources: the exact oracle, the noisy oracle, and their effect on the env."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from shared_schemas.config import EnvConfig, OracleNoise
from sim_server.env import ChaseEnv
from sim_server.observation import OracleObserver, miss_probability

SMALL_CAMERA = {"width": 160, "height": 120}
BOX = (40.0, 50.0, 60.0, 60.0)  # 20 x 10 px


def test_miss_probability_is_linear_between_points_and_flat_beyond() -> None:
    points = [(5.0, 0.0), (15.0, 0.2), (25.0, 0.6)]
    assert miss_probability(points, 1.0) == 0.0
    assert miss_probability(points, 10.0) == pytest.approx(0.1)
    assert miss_probability(points, 20.0) == pytest.approx(0.4)
    assert miss_probability(points, 80.0) == pytest.approx(0.6)
    assert miss_probability([], 10.0) == 0.0


def test_noise_config_refuses_unsorted_points_and_bad_probabilities() -> None:
    with pytest.raises(ValidationError, match="strictly increasing"):
        OracleNoise(miss_rate=[(10.0, 0.1), (5.0, 0.1)])
    with pytest.raises(ValidationError, match=r"\[0, 1\]"):
        OracleNoise(miss_rate=[(10.0, 1.5)])


def test_exact_oracle_passes_the_true_box() -> None:
    observer = OracleObserver(OracleNoise(), 160, 120)
    rng = np.random.default_rng(0)
    assert observer.observe(BOX, 10.0, None, rng).box_px == BOX
    assert observer.observe(None, 10.0, None, rng).box_px is None


def test_noisy_oracle_has_the_configured_jitter_and_miss_rate() -> None:
    noise = OracleNoise(edge_jitter=0.1, miss_rate=[(0.0, 0.0), (20.0, 0.4)])
    observer = OracleObserver(noise, 160, 120)
    rng = np.random.default_rng(1)
    near = [observer.observe(BOX, 0.0, None, rng).box_px for _ in range(2000)]
    assert all(b is not None for b in near)
    errors = np.array([np.subtract(b, BOX) for b in near if b is not None])
    assert errors[:, [0, 2]].std() == pytest.approx(0.1 * 20.0, rel=0.1)
    assert errors[:, [1, 3]].std() == pytest.approx(0.1 * 10.0, rel=0.1)
    far = [observer.observe(BOX, 10.0, None, rng).box_px for _ in range(4000)]
    assert sum(b is None for b in far) / len(far) == pytest.approx(0.2, abs=0.03)


def _run(noise: OracleNoise, seed: int, steps: int = 60) -> tuple[list[float], np.ndarray]:
    env = ChaseEnv(
        EnvConfig(camera=SMALL_CAMERA, seed=seed, scenario="straight", oracle_noise=noise)
    )
    env.reset()
    rewards, boxes = [], []
    rng = np.random.default_rng(7)
    for _ in range(steps):
        state, reward, terminated, truncated, _ = env.step(rng.uniform(-0.2, 0.2, 4))
        rewards.append(float(reward))
        boxes.append(state[-1, :4])
        if terminated or truncated:
            break
    env.close()
    return rewards, np.array(boxes)


def test_noise_changes_what_the_policy_sees_not_the_reward_or_the_flight() -> None:
    noise = OracleNoise(edge_jitter=0.05, miss_rate=[(0.0, 0.1)])
    exact_rewards, exact_boxes = _run(OracleNoise(), seed=3)
    noisy_rewards, noisy_boxes = _run(noise, seed=3)
    again_rewards, again_boxes = _run(noise, seed=3)
    # The reward scores the true box; the same actions fly the same path.
    assert noisy_rewards == exact_rewards
    assert not np.array_equal(noisy_boxes, exact_boxes)
    missed = (noisy_boxes == 0).all(axis=1) & (exact_boxes != 0).any(axis=1)
    assert 0 < missed.sum() < len(missed)
    # A seeded env repeats its noise.
    assert again_rewards == noisy_rewards
    assert np.array_equal(again_boxes, noisy_boxes)
