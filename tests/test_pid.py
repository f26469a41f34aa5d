"""The PID baseline: signs of each loop, integral and anti-windup, search, per-env memory."""

from __future__ import annotations

import numpy as np
import pytest

from shared_schemas.config import EnvConfig, ScenarioName
from sim_server.env import ChaseEnv
from trainer_client.pid import PIDConfig, PIDController, PIDGains
from trainer_client.pid_tuning import get_param, set_param, tune, tuning_seeds
from trainer_client.vector_env import episode_seed

HISTORY = 5
FORWARD, LATERAL, VERTICAL, YAW = range(4)


def state(
    cx: float = 0.5, cy: float = 0.5, size: float = 0.04, vx: float = 0.0, rows: int = HISTORY
) -> np.ndarray:
    """A (history, 8) state: the same box (centre, width) in every row, level flight."""
    h = size * 0.75
    row = [cx - size / 2, cy - h / 2, cx + size / 2, cy + h / 2, vx, 0.0, 0.0, 0.0]
    return np.tile(np.array(row, dtype=np.float32), (rows, 1))


def lost_after(seen: np.ndarray, lost_rows: int) -> np.ndarray:
    """``seen`` with its newest ``lost_rows`` rows replaced by the env's all-zero box."""
    s = seen.copy()
    s[-lost_rows:, :4] = 0.0
    return s


def act1(controller: PIDController, s: np.ndarray) -> np.ndarray:
    return controller.act(s[None])[0]


def fresh(config: PIDConfig | None = None, n: int = 1) -> PIDController:
    c = PIDController(config)
    for i in range(n):
        c.reset(i)
    return c


def test_centred_target_gives_no_turn_or_climb() -> None:
    a = act1(fresh(), state(0.5, 0.5))
    assert abs(a[YAW]) < 1e-6
    assert abs(a[VERTICAL]) < 1e-6
    assert abs(a[LATERAL]) < 1e-6


def test_target_right_turns_clockwise_and_left_turns_ccw() -> None:
    right = act1(fresh(), state(cx=0.7))
    left = act1(fresh(), state(cx=0.3))
    assert right[YAW] < -0.05
    assert left[YAW] > 0.05
    assert right[YAW] == pytest.approx(-left[YAW])


def test_target_low_descends_and_high_climbs() -> None:
    low = act1(fresh(), state(cy=0.7))
    high = act1(fresh(), state(cy=0.3))
    assert low[VERTICAL] < -0.05
    assert high[VERTICAL] > 0.05


def test_small_box_flies_faster_than_big_box() -> None:
    # No command shaping, so one step shows the PID law itself.
    config = PIDConfig(forward_slew=2.0, forward_smoothing=1.0)
    small = act1(fresh(config), state(size=0.01))
    big = act1(fresh(config), state(size=0.15))
    assert small[FORWARD] > big[FORWARD]
    assert small[FORWARD] > 0.0
    assert big[FORWARD] < 0.0  # closer than the following distance: back off


def test_forward_command_is_rate_limited() -> None:
    config = PIDConfig()
    c = fresh(config)
    previous = 0.0
    for _ in range(20):
        a = act1(c, state(size=0.005))
        assert abs(a[FORWARD] - previous) <= config.forward_slew + 1e-9
        previous = a[FORWARD]
    assert previous > 0.0


def test_derivative_reacts_to_the_target_moving() -> None:
    moving = state(cx=0.6)
    moving[:, [0, 2]] += np.linspace(-0.08, 0.0, HISTORY)[:, None]  # drifting right
    still = act1(fresh(), state(cx=0.6))
    drifting = act1(fresh(), moving)
    assert drifting[YAW] < still[YAW] - 0.01


def test_integral_builds_up_under_persistent_error() -> None:
    c = fresh()
    first = act1(c, state(cx=0.6))
    i1 = c.integral[0, 0]
    for _ in range(10):
        last = act1(c, state(cx=0.6))
    assert c.integral[0, 0] > i1 > 0.0
    assert last[YAW] < first[YAW]  # the integral adds to the proportional turn


def test_integral_is_clamped_anti_windup() -> None:
    gains = PIDGains(kp=0.0, ki=1.0, kd=0.0, integral_limit=0.2)
    c = fresh(PIDConfig(yaw=gains))
    for _ in range(500):
        a = act1(c, state(cx=0.9))
    assert c.integral[0, 0] == pytest.approx(0.2)
    assert a[YAW] == pytest.approx(-0.2)
    # Unwinds at once when the error changes sign: nothing stored beyond the clamp.
    for _ in range(3):
        act1(c, state(cx=0.1))
    assert c.integral[0, 0] < 0.2 - 3 * 0.4 * 0.1 + 1e-9


def test_saturated_output_stops_integration() -> None:
    gains = PIDGains(kp=4.0, ki=1.0, kd=0.0, integral_limit=10.0)
    c = fresh(PIDConfig(yaw=gains))
    for _ in range(100):
        a = act1(c, state(cx=0.95))  # kp e = 1.8 saturates alone
    assert a[YAW] == -1.0
    assert c.integral[0, 0] < 0.5  # not 100 steps' worth (4.5)


def test_lost_target_searches_toward_last_seen_side() -> None:
    for cx, sign in ((0.95, -1.0), (0.05, 1.0)):
        c = fresh()
        seen = state(cx=cx, cy=0.2)
        for _ in range(5):
            act1(c, seen)
        for lost in range(1, 20):
            a = act1(c, lost_after(seen, min(lost, HISTORY)))
            assert np.sign(a[YAW]) == sign
            assert a[VERTICAL] > 0.0  # last seen high: climb toward it


def test_lost_target_decays_forward_speed() -> None:
    c = fresh()
    seen = state(size=0.01)
    for _ in range(30):
        cruising = act1(c, seen)[FORWARD]
    assert cruising > 0.2
    speeds = [act1(c, lost_after(seen, HISTORY))[FORWARD] for _ in range(10)]
    assert all(0.0 < b < a for a, b in zip([cruising, *speeds], speeds, strict=False))


def test_search_direction_comes_from_history_after_reset() -> None:
    # The first call of a new controller already has the target leaving in its history.
    c = fresh()
    a = act1(c, lost_after(state(cx=0.9), 2))
    assert a[YAW] < 0.0


def test_reset_clears_only_that_env() -> None:
    c = fresh(n=2)
    batch = np.stack([state(cx=0.7), state(cx=0.3)])
    for _ in range(5):
        c.act(batch)
    before = c.integral
    assert (before[:, 0] != 0).all()
    c.reset(0)
    after = c.integral
    assert (after[0] == 0).all()
    np.testing.assert_array_equal(after[1], before[1])


def test_batch_rows_are_independent() -> None:
    batch = np.stack([state(cx=0.7), state(cx=0.5), state(cx=0.3, cy=0.8)])
    together = fresh(n=3).act(batch)
    for i in range(3):
        alone = act1(fresh(), batch[i])
        np.testing.assert_allclose(together[i], alone)


def test_nan_input_gives_finite_bounded_output() -> None:
    c = fresh(n=3)
    bad = np.stack([state(), state(cx=0.7), state()])
    bad[0] = np.nan
    bad[1, -1, 4] = np.nan  # only a velocity
    bad[2, -1, 2] = np.inf
    for _ in range(3):
        a = c.act(bad)
        assert np.isfinite(a).all()
        assert (np.abs(a) <= 1.0).all()
    assert np.isfinite(c.integral).all()
    assert act1(c, state(cx=0.7))[YAW] < 0.0  # memory still sane afterwards


def test_tracks_a_straight_intruder() -> None:
    env = ChaseEnv(EnvConfig(scenario=ScenarioName.STRAIGHT, max_steps=300))
    try:
        c = fresh()
        s, _ = env.reset(seed=11)
        seen = 0
        distances = []
        for _ in range(300):
            s, _, terminated, truncated, info = env.step(act1(c, s))
            seen += bool(info["visible"])
            distances.append(info["distance_m"])
            if terminated or truncated:
                break
    finally:
        env.close()
    assert seen / 300 > 0.9
    # It follows: hovering in place also keeps a straight flier in view, far away.
    assert np.mean(distances) < 20.0
    assert max(distances[-100:]) < 20.0


def test_tuning_seeds_reproducible_and_apart_from_eval_and_run_seeds() -> None:
    from trainer_client.evaluate import EVAL_SEED

    tuning = tuning_seeds(64)
    assert tuning_seeds(8) == tuning[:8]
    assert len(set(tuning)) == 64
    # Evaluation seeds episodes from EVAL_SEED with lanes scenario * 1000 + episode.
    lanes = [scenario * 1000 + e for scenario in range(12) for e in range(64)]
    eval_seeds = {episode_seed(EVAL_SEED, lane, 0) for lane in lanes}
    run_seeds = {
        episode_seed(b, slot, ep) for b in range(3) for slot in range(8) for ep in range(8)
    }
    assert not (eval_seeds | run_seeds) & set(tuning)


def test_set_param_round_trips_and_validates() -> None:
    config = set_param(PIDConfig(), "yaw.kd", 0.7)
    assert get_param(config, "yaw.kd") == 0.7
    assert config.climb == PIDConfig().climb
    with pytest.raises(ValueError):
        set_param(PIDConfig(), "forward_smoothing", 2.0)


def test_tune_tiny_budget_reports_and_never_gets_worse() -> None:
    best, report = tune(budget=3, episodes=1, max_steps=15, log=False)
    assert report["settings"]["evaluations"] == 3
    assert len(report["history"]) == 3
    assert report["best"]["score"] >= report["start"]["score"]
    assert set(report["best"]["per_scenario"]) >= {"straight", "zigzag", "occlusion"}
    assert isinstance(best, PIDConfig)
