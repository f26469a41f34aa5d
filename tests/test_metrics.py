"""Evaluation metrics (SPEC §2 "Metrics") on hand-made traces with hand-computed answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared_schemas.config import MIXED_STEPS
from trainer_client.metrics import (
    EpisodeMetrics,
    EpisodeTrace,
    discounted_returns,
    episode_metrics,
    longest_run,
    mixed_segments,
    scenario_metrics,
    trailing_run,
    value_error,
)


def make_trace(
    visible: list[bool] | np.ndarray,
    planned: int | None = None,
    terminated: bool = False,
    reward: list[float] | np.ndarray | None = None,
    value: list[float] | np.ndarray | None = None,
    scenario: str = "straight",
    controller: str = "ddpg",
) -> EpisodeTrace:
    """A trace whose per-step arrays are simple enough to sum by hand."""
    vis = np.asarray(visible, dtype=bool)
    n = len(vis)
    rewards = np.ones(n) if reward is None else np.asarray(reward, dtype=np.float64)
    return EpisodeTrace(
        scenario=scenario,
        seed=7,
        controller=controller,
        planned_steps=n if planned is None else planned,
        reward=rewards,
        track=2.0 * rewards,
        align=3.0 * rewards,
        penalty=-np.ones(n),
        visible=vis,
        distance=np.arange(n, dtype=np.float64),
        trajectory_error=np.full(n, 0.5),
        chaser_xyz=np.zeros((n, 3)),
        intruder_xyz=np.ones((n, 3)),
        chaser_yaw=np.zeros(n),
        box=np.zeros((n, 4)),
        action=np.zeros((n, 4)),
        value=np.full(n, np.nan) if value is None else np.asarray(value, dtype=np.float64),
        terminated=terminated,
    )


T, F = True, False


def test_ttt_and_accuracy_over_the_planned_steps() -> None:
    m = episode_metrics(make_trace([T, T, F, T, F]))
    assert (m.ttt, m.steps, m.planned_steps) == (3, 5, 5)
    assert m.tracking_accuracy == pytest.approx(0.6)


def test_an_early_terminated_episode_counts_unflown_steps_as_lost() -> None:
    m = episode_metrics(make_trace([T, F, F], planned=10, terminated=True))
    assert m.ttt == 1
    assert m.tracking_accuracy == pytest.approx(0.1)  # 1 of 10 planned, not 1 of 3 flown
    assert m.longest_lost_streak == 2 + 7  # the trailing lost run plus the 7 unflown steps


def test_longest_lost_streak() -> None:
    assert episode_metrics(make_trace([F, F, T, F, F, F, T])).longest_lost_streak == 3
    # terminated: trailing 2 lost + 3 unflown = 5 beats the inner run of 4
    trace = make_trace([F, F, F, F, T, F, F], planned=10, terminated=True)
    assert episode_metrics(trace).longest_lost_streak == 5
    # terminated, but an inner run is longer than trailing + unflown
    trace = make_trace([F] * 6 + [T, F], planned=9, terminated=True)
    assert episode_metrics(trace).longest_lost_streak == 6
    # cut short without termination: nothing is added
    assert episode_metrics(make_trace([T, F, F], planned=10)).longest_lost_streak == 2


def test_run_helpers() -> None:
    assert longest_run(np.array([], dtype=bool)) == 0
    assert longest_run(np.array([T, T, F, T])) == 2
    assert trailing_run(np.array([T, F, T, T])) == 2
    assert trailing_run(np.array([T, T, F])) == 0
    assert trailing_run(np.array([T, T])) == 2
    assert trailing_run(np.array([], dtype=bool)) == 0


def test_means_and_reward_sums() -> None:
    m = episode_metrics(make_trace([T] * 4, reward=[1.0, 2.0, 3.0, 4.0]))
    assert m.mean_distance_m == pytest.approx((0 + 1 + 2 + 3) / 4)
    assert m.mean_trajectory_error_m == pytest.approx(0.5)
    assert m.total_reward == pytest.approx(10.0)
    assert m.track == pytest.approx(20.0)
    assert m.align == pytest.approx(30.0)
    assert m.penalty == pytest.approx(-4.0)


def test_discounted_returns() -> None:
    g = discounted_returns(np.array([1.0, 2.0, 3.0]), 0.5)
    np.testing.assert_allclose(g, [2.75, 3.5, 3.0])
    g = discounted_returns(np.array([1.0, 2.0, 3.0]), 0.5, tail=4.0)
    np.testing.assert_allclose(g, [3.25, 4.5, 5.0])


def test_value_error_bootstraps_only_truncated_episodes() -> None:
    rewards, values = [1.0, 2.0, 3.0], [2.0, 3.0, 4.0]
    terminated = make_trace([T] * 3, reward=rewards, value=values, terminated=True)
    # G = [2.75, 3.5, 3.0] → |G − Q| = [0.75, 0.5, 1.0]
    assert value_error(terminated, 0.5) == pytest.approx(0.75)
    truncated = make_trace([T] * 3, reward=rewards, value=values)
    # G = [3.25, 4.5, 5.0] (tail = last Q = 4) → |G − Q| = [1.25, 1.5, 1.0]
    assert value_error(truncated, 0.5) == pytest.approx(1.25)
    assert episode_metrics(truncated, gamma=0.5).value_error == pytest.approx(1.25)


def test_value_error_is_none_without_q_values() -> None:
    assert episode_metrics(make_trace([T] * 3)).value_error is None  # PID: all NaN
    partial = make_trace([T] * 3, value=[1.0, np.nan, 2.0])
    assert value_error(partial, 0.99) is None
    assert value_error(make_trace([]), 0.99) is None


SEGMENTS = [
    ("straight 5 m/s", 0, 2000),
    ("zigzag 5 m/s", 2000, 6000),
    ("sinusoidal 5 m/s", 6000, 10000),
    ("zigzag 10 m/s", 10000, 12000),
    ("varying_speed", 12000, 14000),
    ("random", 14000, 17500),
]


def mixed_trace() -> EpisodeTrace:
    """Segment k: intruder seen for its first 100·(k+1) steps, reward k on every step."""
    visible = np.zeros(MIXED_STEPS, dtype=bool)
    reward = np.zeros(MIXED_STEPS)
    for k, (_, start, end) in enumerate(SEGMENTS):
        visible[start : start + 100 * (k + 1)] = True
        reward[start:end] = k
    return make_trace(visible, reward=reward, scenario="mixed")


def test_mixed_segments_boundaries_and_ttt() -> None:
    assert MIXED_STEPS == 17_500
    segments = mixed_segments(mixed_trace())
    got = [(s.behaviour, s.start_step, s.end_step) for s in segments]
    assert got == SEGMENTS
    for k, (seg, (_, start, end)) in enumerate(zip(segments, SEGMENTS, strict=True)):
        assert seg.segment == k
        assert seg.ttt == 100 * (k + 1)
        assert seg.tracking_accuracy == pytest.approx(100 * (k + 1) / (end - start))
        assert seg.mean_reward == pytest.approx(k)


def test_mixed_segments_of_an_episode_ended_early() -> None:
    full = mixed_trace()
    cut = make_trace(full.visible[:3000], planned=MIXED_STEPS, terminated=True, scenario="mixed")
    segments = mixed_segments(cut)
    assert [s.ttt for s in segments] == [100, 200, 0, 0, 0, 0]
    # segment 1 flew 1000 of its 4000 steps: the accuracy is over all 4000
    assert segments[1].tracking_accuracy == pytest.approx(200 / 4000)
    assert segments[1].mean_reward == pytest.approx(1.0)
    assert [s.mean_reward for s in segments[2:]] == [None] * 4


def test_scenario_metrics_aggregates_over_planned_steps() -> None:
    a = episode_metrics(
        make_trace([T] * 8 + [F] * 2, reward=[1.0] * 10, value=[0.0] * 10, terminated=True)
    )
    b = episode_metrics(make_trace([T, T, T, F, F], planned=10, terminated=True, reward=[4.0] * 5))
    s = scenario_metrics([a, b])
    assert (s.scenario, s.controller, s.episodes) == ("straight", "ddpg", 2)
    assert (s.steps, s.ttt) == (15, 11)
    assert s.tracking_accuracy == pytest.approx(11 / 20)  # total TTT / total planned
    assert s.min_tracking_accuracy == pytest.approx(0.3)
    assert s.mean_total_reward == pytest.approx(15.0)  # totals 10 and 20
    assert s.std_total_reward == pytest.approx(5.0)  # population std
    assert s.mean_track == pytest.approx(30.0)
    assert s.mean_align == pytest.approx(45.0)
    assert s.mean_penalty == pytest.approx(-7.5)
    # Weighted by steps flown: a (10 steps, 4.5 m) and b (5 steps, 2.0 m).
    assert s.mean_distance_m == pytest.approx((4.5 * 10 + 2.0 * 5) / 15)
    assert s.mean_trajectory_error_m == pytest.approx(0.5)
    assert s.mean_episode_length == pytest.approx(7.5)
    assert s.terminated_episodes == 2
    assert s.longest_lost_streak == 2 + 5  # b: trailing 2 + 5 unflown
    assert a.value_error is not None and b.value_error is None
    assert s.mean_value_error == pytest.approx(a.value_error)  # None episodes left out


def test_scenario_metrics_needs_episodes() -> None:
    with pytest.raises(ValueError):
        scenario_metrics([])
    one: EpisodeMetrics = episode_metrics(make_trace([T]))
    assert scenario_metrics([one]).mean_value_error is None


def test_trace_save_load_round_trip(tmp_path: Path) -> None:
    trace = make_trace([T, F, T], planned=5, terminated=True, value=[1.0, 2.0, 3.0])
    trace.frames = {0: "ddpg_zigzag_00000.jpg", 2: "ddpg_zigzag_00002.jpg"}
    path = tmp_path / "trace.npz"
    trace.save(path)
    back = EpisodeTrace.load(path)
    for name in ("scenario", "seed", "controller", "planned_steps", "terminated", "frames"):
        assert getattr(back, name) == getattr(trace, name), name
    for name in ("reward", "visible", "distance", "chaser_xyz", "box", "action", "value"):
        np.testing.assert_array_equal(getattr(back, name), getattr(trace, name))
    assert back.visible.dtype == np.bool_
    assert episode_metrics(back) == episode_metrics(trace)


def test_detection_rate_scores_observed_boxes_against_true_boxes() -> None:
    from trainer_client.metrics import box_iou, detection_rate

    a = np.array([[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0]])
    b = np.array([[0.0, 0.0, 1.0, 1.0], [0.5, 0.0, 1.5, 1.0]])
    assert box_iou(a, b).tolist() == pytest.approx([1.0, 1 / 3])
    trace = make_trace([True, True, True, False])
    trace.box = np.array([[0.1, 0.1, 0.3, 0.3]] * 4)
    # exact, shifted by half its width (IoU 1/3), slightly off (IoU 0.81), not visible
    trace.true_box = np.array(
        [[0.1, 0.1, 0.3, 0.3], [0.2, 0.1, 0.4, 0.3], [0.1, 0.1, 0.3, 0.28], [np.nan] * 4]
    )
    assert detection_rate(trace) == pytest.approx(2 / 3)
    trace.true_box = np.zeros((0, 4))  # an old trace without true boxes
    assert detection_rate(trace) is None


def test_drone_detection_rate_scores_the_same_boxes_against_the_drones_pixels(
    tmp_path: Path,
) -> None:
    from trainer_client.metrics import detection_rate

    trace = make_trace([True, True, True, False])
    # A drone 3 units across, boxed exactly; its hull box one unit wider on each side
    # (IoU 9/25: a miss against the hull), the drone's pixels found on two of the three
    # in-view steps.
    trace.box = np.array([[10.0, 10.0, 13.0, 13.0]] * 4)
    trace.true_box = np.array([[9.0, 9.0, 14.0, 14.0]] * 3 + [[np.nan] * 4])
    trace.drone_box = np.array([[10.0, 10.0, 13.0, 13.0]] * 2 + [[np.nan] * 4] * 2)
    metrics = episode_metrics(trace)
    assert metrics.detection_rate == 0.0
    assert metrics.drone_detection_rate == 1.0  # over the two steps that had a drone box
    assert detection_rate(trace, trace.drone_box) == 1.0
    oracle = make_trace([True, True])  # oracle mode: no drone boxes at all
    assert episode_metrics(oracle).drone_detection_rate is None
    # Scenario figures weigh each episode by its in-view steps, None where none had one.
    other = make_trace([True])
    other.box = np.array([[10.0, 10.0, 13.0, 13.0]])
    other.true_box = other.drone_box = np.array([[50.0, 50.0, 53.0, 53.0]])  # a miss
    summary = scenario_metrics([metrics, episode_metrics(other)])
    assert summary.drone_detection_rate == pytest.approx(3 / 4)
    assert scenario_metrics([episode_metrics(oracle)]).drone_detection_rate is None
    path = tmp_path / "trace.npz"
    trace.save(path)
    np.testing.assert_array_equal(EpisodeTrace.load(path).drone_box, trace.drone_box)
