"""The env core: Gymnasium contract, determinism, clipping, episode ends."""

from __future__ import annotations

import hashlib
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pydantic import ValidationError

from shared_schemas.config import TRAINING_SCENARIOS, EnvConfig, ScenarioName
from sim_server import ENV_ID
from sim_server.env import SPAWN_FLOOR_M, ChaseEnv, PathMemory
from sim_server.errors import EpisodeOver

SMALL_CAMERA = {"width": 160, "height": 120}


def make(**overrides: object) -> ChaseEnv:
    return ChaseEnv(EnvConfig.model_validate({"camera": SMALL_CAMERA, **overrides}))


def test_check_env_passes() -> None:
    env = gym.make(ENV_ID, config={"seed": 0, "camera": SMALL_CAMERA}, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_registered_with_gymnasium() -> None:
    env = gym.make(ENV_ID, config={"seed": 1, "camera": SMALL_CAMERA})
    state, info = env.reset()
    assert state.shape == (5, 8) and state.dtype == np.float32
    assert env.observation_space.contains(state)
    assert info["visible"]
    env.close()


def trajectory_hash(seed: int, steps: int = 150) -> str:
    env = make(seed=seed, scenario="random")
    env.reset()
    rng = np.random.default_rng(99)
    digest = hashlib.sha256()
    for _ in range(steps):
        _, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 4))
        digest.update(np.array(env.chaser.read().position + env.intruder.read().position).tobytes())
        digest.update(np.float64(reward).tobytes())
        if terminated or truncated:
            break
    env.close()
    return digest.hexdigest()


def test_same_seed_and_actions_give_the_same_trajectory() -> None:
    assert trajectory_hash(5) == trajectory_hash(5)
    assert trajectory_hash(5) != trajectory_hash(6)


def test_reset_with_the_same_seed_repeats_the_episode() -> None:
    env = make(seed=2)
    first, _ = env.reset(seed=8)
    for _ in range(10):
        env.step([0.5, 0.0, 0.0, 0.2])
    again, _ = env.reset(seed=8)
    assert np.array_equal(first, again)
    env.close()


@pytest.mark.parametrize("scenario", [*TRAINING_SCENARIOS, ScenarioName.MIXED])
def test_every_scenario_spawns_the_intruder_in_view(scenario: ScenarioName) -> None:
    env = make(scenario=scenario.value)
    for seed in range(3):
        state, info = env.reset(seed=seed)
        assert info["visible"], f"{scenario} seed {seed}"
        assert info["scenario"] == scenario.value
        assert state[-1, 2] > state[-1, 0] and state[-1, 3] > state[-1, 1]
        for _ in range(5):
            env.step([0.0, 0.0, 0.0, 0.0])
    env.close()


def spawn_elevations(env: ChaseEnv, seeds: range) -> list[float]:
    """The intruder's angle above the chaser's horizontal at each seed's spawn, degrees."""
    angles = []
    for seed in seeds:
        env.reset(seed=seed)
        (cx, cy, cz), (ix, iy, iz) = env.chaser.read().position, env.path.origin
        angles.append(math.degrees(math.atan2(iz - cz, math.hypot(ix - cx, iy - cy))))
    return angles


def test_the_intruder_spawns_at_the_elevations_asked_for() -> None:
    env = make(spawn={"min_elevation_deg": -25.0, "max_elevation_deg": -15.0})
    below = spawn_elevations(env, range(6))
    env.close()
    assert all(-25.0 - 1e-6 <= e <= -15.0 + 1e-6 for e in below), below
    env = make()
    level = spawn_elevations(env, range(6))
    env.close()
    assert all(abs(e) <= 5.0 + 1e-6 for e in level), level


def test_a_spawn_elevation_out_of_view_is_clipped_into_it() -> None:
    # 80 deg across at 4:3 sees 32 deg either side of the axis; the spawn keeps 5 inside.
    env = make(
        spawn={
            "min_elevation_deg": -60.0,
            "max_elevation_deg": -50.0,
            "min_altitude_m": 50.0,
            "max_altitude_m": 50.0,
        }
    )
    edge = env.camera.vfov_deg / 2.0 - 5.0
    angles = spawn_elevations(env, range(3))
    assert all(e == pytest.approx(-edge, abs=1e-6) for e in angles), angles
    assert env.reset(seed=0)[1]["visible"]
    env.close()


def test_a_spawn_under_the_chaser_stays_above_the_ground() -> None:
    env = make(
        spawn={
            "min_elevation_deg": -30.0,
            "max_elevation_deg": -30.0,
            "min_altitude_m": 4.0,
            "max_altitude_m": 4.0,
        }
    )
    for seed in range(3):
        env.reset(seed=seed)
        assert env.path.origin[2] >= SPAWN_FLOOR_M - 1e-6
    env.close()


def test_spawn_elevations_out_of_order_are_refused_by_name() -> None:
    with pytest.raises(ValidationError, match="min_elevation_deg"):
        EnvConfig.model_validate({"spawn": {"min_elevation_deg": 5.0, "max_elevation_deg": -5.0}})


def test_any_draws_several_behaviours() -> None:
    env = make(scenario="any", seed=0)
    drawn = {env.reset()[1]["scenario"] for _ in range(20)}
    env.close()
    assert len(drawn) >= 4


def test_setpoint_moves_at_most_2_mps_per_step() -> None:
    env = make(seed=3)
    env.reset()
    forwards = []
    for _ in range(10):
        info = env.step_wire([1.0, -1.0, 0.0, 0.5]).info
        forwards.append(info.setpoint.forward_mps)
    assert forwards[:4] == pytest.approx([2.0, 4.0, 6.0, 8.0])
    assert forwards[-1] == pytest.approx(env.config.action.max_forward_mps)
    assert info.setpoint.lateral_mps == pytest.approx(-env.config.action.max_lateral_mps)
    assert info.setpoint.yaw_rate_dps == pytest.approx(0.5 * env.config.action.max_yaw_rate_dps)
    env.close()


def test_losing_the_intruder_terminates_with_the_lost_penalty() -> None:
    env = make(seed=4, scenario="straight", lost_limit=50)
    env.reset()
    lost_steps = 0
    for step in range(400):
        # turn half round (90 deg/s for 2 s), then keep looking away
        yaw = 1.0 if step < 20 else 0.0
        _, reward, terminated, truncated, info = env.step([0.0, 0.0, 0.0, yaw])
        lost_steps = info["steps_lost"]
        if terminated:
            break
    assert terminated and not truncated
    assert lost_steps == 50
    assert info["reward_terms"]["penalty"] == pytest.approx(-250.0)
    assert reward == pytest.approx(0.4 * -100.0 + 0.4 * -150.0 + 0.2 * -250.0)
    with pytest.raises(EpisodeOver):
        env.step([0.0, 0.0, 0.0, 0.0])
    assert step >= 49
    env.close()


def test_step_limit_truncates_and_does_not_terminate() -> None:
    env = make(seed=5, scenario="straight", max_steps=20)
    env.reset()
    for i in range(20):
        _, _, terminated, truncated, _ = env.step([0.3, 0.0, 0.0, 0.0])
        assert truncated == (i == 19)
        assert not terminated
    env.close()


def test_step_before_reset_is_refused() -> None:
    env = make()
    with pytest.raises(EpisodeOver):
        env.step([0.0, 0.0, 0.0, 0.0])
    env.close()


def test_occlusion_scenario_hides_the_intruder_behind_buildings() -> None:
    env = make(seed=0, scenario="occlusion", max_steps=600)
    env.reset()
    occluded = 0
    for _ in range(600):
        _, _, terminated, truncated, info = env.step([0.0, 0.0, 0.0, 0.0])
        occluded += info["occluded"]
        if terminated or truncated:
            break
    env.close()
    assert occluded > 0


def test_too_close_is_penalised_every_step() -> None:
    env = make(
        seed=6,
        scenario="straight",
        spawn={"min_distance_m": 3.0, "max_distance_m": 3.0},
        reward={"safety_distance_m": 5.0},
    )
    _, info = env.reset()
    _, _, _, _, info = env.step([0.0, 0.0, 0.0, 0.0])
    assert info["too_close"] and info["reward_terms"]["penalty"] == pytest.approx(-50.0)
    env.close()


def test_path_memory_distance_to_the_flown_path() -> None:
    memory = PathMemory(capacity=2)
    for x in range(0, 50, 5):
        memory.add((float(x), 0.0, 10.0))
    assert memory.distance((12.0, 3.0, 10.0)) == pytest.approx(3.0)
    assert memory.distance((-4.0, 0.0, 13.0)) == pytest.approx(5.0)
    assert memory.distance((60.0, 0.0, 10.0)) == pytest.approx(15.0)


def test_intruder_flies_its_reference_closely() -> None:
    env = make(seed=7, scenario="zigzag", lost_limit=10_000)
    env.reset()
    errors = []
    for _ in range(200):
        env.step([0.5, 0.0, 0.0, 0.0])
        ref = env.path.advance(env.time_s, 0.0, env.chaser.read().position)
        errors.append(math.dist(ref.position, env.intruder.read().position))
    env.close()
    assert np.median(errors) < 2.0 and max(errors) < 5.0
