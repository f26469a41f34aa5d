"""The paper's evaluation metrics (§5.4, §6.6; SPEC §2), computed from recorded episodes.

An ``EpisodeTrace`` is what evaluation records at every step of one episode; the
functions here turn traces into numbers and nothing else, so they can be checked
on hand-made traces. Definitions:

* TTT (total tracking time): steps with the intruder in the chaser's view (oracle
  visibility, whatever the observation source);
* tracking accuracy: TTT over the *planned* steps of the episode. An episode ended
  early by losing the intruder counts its remaining steps as not tracked, so a
  controller cannot score well by failing fast;
* mean chase distance and mean trajectory error (the chaser's distance to the path
  the intruder has flown so far), in metres, over the steps flown;
* detection rate: the share of steps with the intruder in view whose observed box
  matches the true box at IoU ≥ 0.5 (1 by construction with oracle observations;
  the detector's figure in detector mode). The true box is the projected hull, as
  SPEC §2 has it; the drone detection rate scores the same boxes against the box of
  the drone's own rendered pixels instead, which is what the detector's labels are and
  its model card scores (the hull box is up to a pixel wider on each side, a large
  share of a box 3 px tall);
* value error: mean |G_t − Q(s_t, a_t)|, G_t the discounted return-to-go (bootstrapped
  with the critic's value of the next state when the episode was cut by its step
  limit), in the reward the critic learned (the paper's plus the training offset).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from shared_schemas.config import MIXED_SCHEDULE

TRACE_ARRAYS = (
    "reward",
    "track",
    "align",
    "penalty",
    "visible",
    "distance",
    "trajectory_error",
    "chaser_xyz",
    "intruder_xyz",
    "chaser_yaw",
    "box",
    "action",
    "value",
)
TRUTH_ARRAYS = ("true_box", "drone_box")
"""Per-step boxes the observed ``box`` is scored against (NaN rows: none that step)."""


@dataclass
class EpisodeTrace:
    """One evaluation episode, step by step (arrays of length ``steps``)."""

    scenario: str
    seed: int
    controller: str
    planned_steps: int
    reward: np.ndarray
    track: np.ndarray
    align: np.ndarray
    penalty: np.ndarray
    visible: np.ndarray
    distance: np.ndarray
    trajectory_error: np.ndarray
    chaser_xyz: np.ndarray
    intruder_xyz: np.ndarray
    chaser_yaw: np.ndarray
    box: np.ndarray
    action: np.ndarray
    value: np.ndarray
    terminated: bool = False
    tail_value: float = float("nan")
    """Q(s_T, μ(s_T)) of the state after the last step: a truncated return's bootstrap."""
    value_offset: float = 0.0
    """The critic values ``reward + value_offset`` (the offset it was trained with)."""
    frames: dict[int, str] = field(default_factory=dict)
    true_box: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    """The oracle box per step (NaN where not visible), to score the observed ``box``."""
    drone_box: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    """The box of the drone's rendered pixels per step (NaN where none: oracle mode)."""

    @property
    def steps(self) -> int:
        return len(self.reward)

    def save(self, path: Path) -> None:
        meta = {
            "scenario": self.scenario,
            "seed": self.seed,
            "controller": self.controller,
            "planned_steps": self.planned_steps,
            "terminated": self.terminated,
            "tail_value": self.tail_value,
            "value_offset": self.value_offset,
            "frames": {str(k): v for k, v in self.frames.items()},
        }
        arrays = {name: getattr(self, name) for name in (*TRACE_ARRAYS, *TRUTH_ARRAYS)}
        np.savez_compressed(path, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: Path) -> EpisodeTrace:
        with np.load(path) as data:
            meta: dict[str, Any] = json.loads(str(data["meta"]))
            arrays = {name: data[name] for name in TRACE_ARRAYS}
            # Traces written before a truth array existed load without it.
            truths: dict[str, Any] = {
                n: data[n] if n in data else np.zeros((0, 4)) for n in TRUTH_ARRAYS
            }
        frames = {int(k): v for k, v in meta.pop("frames").items()}
        return cls(**meta, **arrays, **truths, frames=frames)


class EpisodeMetrics(BaseModel):
    scenario: str
    seed: int
    controller: str
    steps: int
    planned_steps: int
    terminated: bool
    total_reward: float
    track: float
    align: float
    penalty: float
    ttt: int
    tracking_accuracy: float
    mean_distance_m: float
    mean_trajectory_error_m: float
    longest_lost_streak: int
    value_error: float | None
    detection_rate: float | None = None
    drone_detection_rate: float | None = None


class SegmentMetrics(BaseModel):
    """TTT over one segment of the mixed track (paper Fig. 11)."""

    segment: int
    behaviour: str
    start_step: int
    end_step: int
    ttt: int
    tracking_accuracy: float
    mean_reward: float | None


class ScenarioMetrics(BaseModel):
    """The mean over a scenario's episodes (and the spread where it matters)."""

    scenario: str
    controller: str
    episodes: int
    steps: int
    ttt: int
    tracking_accuracy: float
    min_tracking_accuracy: float
    mean_total_reward: float
    std_total_reward: float
    mean_track: float
    mean_align: float
    mean_penalty: float
    mean_distance_m: float
    mean_trajectory_error_m: float
    mean_episode_length: float
    terminated_episodes: int
    longest_lost_streak: int
    mean_value_error: float | None
    detection_rate: float | None = None
    drone_detection_rate: float | None = None


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of ``True`` in a boolean array."""
    best = run = 0
    for flag in np.asarray(mask, dtype=bool):
        run = run + 1 if flag else 0
        best = max(best, run)
    return best


def discounted_returns(rewards: np.ndarray, gamma: float, tail: float = 0.0) -> np.ndarray:
    """G_t = r_t + γ·G_{t+1}, with G_T = ``tail``."""
    out = np.empty(len(rewards), dtype=np.float64)
    g = tail
    for t in range(len(rewards) - 1, -1, -1):
        g = float(rewards[t]) + gamma * g
        out[t] = g
    return out


def value_error(trace: EpisodeTrace, gamma: float) -> float | None:
    values = np.asarray(trace.value, dtype=np.float64)
    if trace.steps == 0 or not np.isfinite(values).all():
        return None
    if trace.terminated:
        tail = 0.0
    else:  # without the next state's value, the last one is the nearest estimate
        tail = trace.tail_value if np.isfinite(trace.tail_value) else float(values[-1])
    rewards = np.asarray(trace.reward, dtype=np.float64) + trace.value_offset
    return float(np.mean(np.abs(discounted_returns(rewards, gamma, tail) - values)))


def episode_metrics(trace: EpisodeTrace, gamma: float = 0.99) -> EpisodeMetrics:
    visible = np.asarray(trace.visible, dtype=bool)
    ttt = int(visible.sum())
    steps = trace.steps
    lost = ~visible
    streak = longest_run(lost)
    if trace.terminated:
        # Steps never flown (the episode ended by losing the intruder) stay lost.
        streak = max(streak, trailing_run(lost) + max(0, trace.planned_steps - steps))
    return EpisodeMetrics(
        scenario=trace.scenario,
        seed=trace.seed,
        controller=trace.controller,
        steps=steps,
        planned_steps=trace.planned_steps,
        terminated=trace.terminated,
        total_reward=float(np.sum(trace.reward)),
        track=float(np.sum(trace.track)),
        align=float(np.sum(trace.align)),
        penalty=float(np.sum(trace.penalty)),
        ttt=ttt,
        tracking_accuracy=ttt / max(1, trace.planned_steps),
        mean_distance_m=_mean(trace.distance),
        mean_trajectory_error_m=_mean(trace.trajectory_error),
        longest_lost_streak=streak,
        value_error=value_error(trace, gamma),
        detection_rate=detection_rate(trace),
        drone_detection_rate=detection_rate(trace, trace.drone_box),
    )


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of two (N, 4) arrays of (x_low, y_low, x_high, y_high) boxes, row by row."""
    w = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    h = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = w * h
    area = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return np.where(area - inter > 0, inter / np.maximum(area - inter, 1e-12), 0.0)


def detection_rate(trace: EpisodeTrace, truth: np.ndarray | None = None) -> float | None:
    """Share of in-view steps whose observed box has IoU ≥ 0.5 with ``truth``.

    ``truth`` is the trace's hull box unless given (``trace.drone_box``); steps where it
    is NaN do not count, and None means no step had one.
    """
    truth = trace.true_box if truth is None else truth
    if len(truth) != trace.steps:
        return None
    seen = np.asarray(trace.visible, dtype=bool) & np.isfinite(truth).all(axis=1)
    if not seen.any():
        return None
    return float(np.mean(box_iou(trace.box[seen], truth[seen]) >= 0.5))


def trailing_run(mask: np.ndarray) -> int:
    """Length of the run of ``True`` at the end of a boolean array."""
    flags = np.asarray(mask, dtype=bool)
    return len(flags) if flags.all() else int(np.argmin(flags[::-1]))


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else 0.0


def mixed_segments(trace: EpisodeTrace) -> list[SegmentMetrics]:
    """Per-segment TTT over the §6.5 mixed track; unflown steps count as lost."""
    visible = np.asarray(trace.visible, dtype=bool)
    out = []
    start = 0
    for index, (behaviour, speed, end) in enumerate(MIXED_SCHEDULE):
        flown = visible[start:end]
        label = f"{behaviour.value} {speed:g} m/s" if speed else behaviour.value
        rewards = trace.reward[start:end]
        out.append(
            SegmentMetrics(
                segment=index,
                behaviour=label,
                start_step=start,
                end_step=end,
                ttt=int(flown.sum()),
                tracking_accuracy=float(flown.sum()) / (end - start),
                mean_reward=float(np.mean(rewards)) if len(rewards) else None,
            )
        )
        start = end
    return out


def scenario_metrics(episodes: list[EpisodeMetrics]) -> ScenarioMetrics:
    if not episodes:
        raise ValueError("no episodes to summarise")
    rewards = np.array([e.total_reward for e in episodes])
    planned = sum(e.planned_steps for e in episodes)
    ttt = sum(e.ttt for e in episodes)
    errors = [e.value_error for e in episodes if e.value_error is not None]
    steps = [max(1, e.steps) for e in episodes]
    return ScenarioMetrics(
        scenario=episodes[0].scenario,
        controller=episodes[0].controller,
        episodes=len(episodes),
        steps=sum(e.steps for e in episodes),
        ttt=ttt,
        tracking_accuracy=ttt / max(1, planned),
        min_tracking_accuracy=min(e.tracking_accuracy for e in episodes),
        mean_total_reward=float(rewards.mean()),
        std_total_reward=float(rewards.std()),
        mean_track=float(np.mean([e.track for e in episodes])),
        mean_align=float(np.mean([e.align for e in episodes])),
        mean_penalty=float(np.mean([e.penalty for e in episodes])),
        # Per step flown, so a short episode weighs what it flew.
        mean_distance_m=float(np.average([e.mean_distance_m for e in episodes], weights=steps)),
        mean_trajectory_error_m=float(
            np.average([e.mean_trajectory_error_m for e in episodes], weights=steps)
        ),
        mean_episode_length=float(np.mean([e.steps for e in episodes])),
        terminated_episodes=sum(e.terminated for e in episodes),
        longest_lost_streak=max(e.longest_lost_streak for e in episodes),
        mean_value_error=float(np.mean(errors)) if errors else None,
        detection_rate=_in_view_mean([(e.detection_rate, e.ttt) for e in episodes]),
        drone_detection_rate=_in_view_mean([(e.drone_detection_rate, e.ttt) for e in episodes]),
    )


def _in_view_mean(rates: list[tuple[float | None, int]]) -> float | None:
    """Episodes' rates weighted by their in-view steps (None: no episode had one)."""
    rated = [(r, n) for r, n in rates if r is not None]
    return sum(r * n for r, n in rated) / max(1, sum(n for _, n in rated)) if rated else None
