"""Peers, side by side in one run: what a user would otherwise pick, on the same work.

(a) **Env stepping**, 4 envs, seeded random actions, steps/s: our env in one process
    (round-robin), over HTTP (``RemoteVectorEnv``: one batched request per server per
    step, on one and on two loopback sim servers), and Gymnasium's ``AsyncVectorEnv``
    of our ``ChaseEnv`` (one worker process per env: the local alternative).
(b) **Learners** on the same env and budget (``--budget`` transitions, one env): our
    DDPG as the project trains it (a residual over the PID) and as plain DDPG
    (``base_controller="none"``), beside Stable-Baselines3's DDPG and TD3 (optional
    extra: ``pip install -e '.[peers]'``) with the same networks, batch, learning
    rates, discount, soft-update rate, warm-up and reward transform, stepping the same
    env over HTTP (``RemoteChaseEnv``). Wall clock, updates/s, and tracking accuracy
    (TTT / steps, SPEC §2) of the final policy on the same seeded episodes. A short
    budget says how fast each learns and runs, not how good each gets.
(c) **Detectors** on the same held-out frames (the dataset's test split): our CNN
    beside a classical OpenCV pipeline (black-hat + top-hat morphology, a
    threshold, contours, the largest blob's box; its two constants picked on the
    validation split). Background subtraction proper
    (MOG2) needs a static camera and a sequence; the chaser's camera moves and the
    frames are independent, so the single-frame morphology is the classical method
    that applies. Detection rate at IoU >= 0.5 over frames with a drone, false alarms
    on empty frames, ms per frame.

    python bench/peers.py [--budget 5000] [--weights PATH] [--data data/detector]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
import torch

from detector_service.data import YoloDataset
from detector_service.evaluation import iou
from detector_service.model import Detector, load_weights
from detector_service.settings import DEFAULT_WEIGHTS
from shared_schemas.config import EnvConfig
from sim_server.env import ChaseEnv
from trainer_client.ddpg import DDPGConfig
from trainer_client.local_server import LocalSimServer
from trainer_client.policy import load_policy
from trainer_client.remote_env import RemoteChaseEnv
from trainer_client.training import POLICY_NAME, TrainConfig, Trainer
from trainer_client.vector_env import RemoteVectorEnv

ENVS = 4
STEP_CONFIG = EnvConfig(lost_limit=100_000)  # (a): episodes run to the step limit
LEARN_CONFIG = EnvConfig()  # (b): the task as trained: any scenario, lost after 50 steps
EVAL_SEEDS = (101, 102, 103)
Box = tuple[float, float, float, float]


# ---- (a) env stepping ------------------------------------------------------------------------


def actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, ENVS, 4)).astype(np.float32)


def in_process(steps: int) -> float:
    envs = [ChaseEnv(STEP_CONFIG.model_copy(update={"seed": i})) for i in range(ENVS)]
    for env in envs:
        env.reset()
    todo = actions(steps)
    start = time.perf_counter()
    for row in todo:
        for env, action in zip(envs, row, strict=True):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
    elapsed = time.perf_counter() - start
    for env in envs:
        env.close()
    return steps * ENVS / elapsed


def make_env(seed: int) -> Callable[[], ChaseEnv]:
    return lambda: ChaseEnv(STEP_CONFIG.model_copy(update={"seed": seed}))


def vector_steps(vec: gym.vector.VectorEnv[Any, Any, Any], steps: int) -> float:
    vec.reset(seed=0)
    todo = actions(steps)
    start = time.perf_counter()
    for row in todo:
        vec.step(row)
    elapsed = time.perf_counter() - start
    vec.close()
    return steps * ENVS / elapsed


def stepping(steps: int) -> dict[str, Any]:
    results: dict[str, float] = {"in_process": in_process(steps)}
    with LocalSimServer() as one, LocalSimServer() as two:
        results["http_one_server"] = vector_steps(RemoteVectorEnv([one], ENVS, STEP_CONFIG), steps)
        results["http_two_servers"] = vector_steps(
            RemoteVectorEnv([one, two], ENVS, STEP_CONFIG), steps
        )
    async_vec = gym.vector.AsyncVectorEnv([make_env(i) for i in range(ENVS)])
    results["gymnasium_async_vector_env"] = vector_steps(async_vec, steps)
    base = results["in_process"]
    return {
        "envs": ENVS,
        "steps_per_env": steps,
        "steps_per_s": {k: round(v, 1) for k, v in results.items()},
        "ratio_to_in_process": {k: round(v / base, 3) for k, v in results.items()},
    }


# ---- (b) learners ----------------------------------------------------------------------------


def ddpg_config(budget: int, base: str) -> DDPGConfig:
    """The project's defaults, with the warm-ups and the noise decay fitted to ``budget``."""
    return DDPGConfig(
        base_controller=base,
        warmup_steps=min(1000, budget // 5),
        critic_warmup_updates=min(1000, budget // 5),
        noise_decay_steps=budget,
    )


def tracking_accuracy(act: Callable[[np.ndarray], np.ndarray], reset: Callable[[], None]) -> float:
    """TTT / steps over ``EVAL_SEEDS`` episodes of the learning env, in this process."""
    seen = steps = 0
    for seed in EVAL_SEEDS:
        env = ChaseEnv(LEARN_CONFIG.model_copy(update={"seed": seed}))
        state, _ = env.reset(seed=seed)
        reset()
        for _ in range(LEARN_CONFIG.max_steps):
            state, _, terminated, truncated, info = env.step(act(state[None])[0])
            seen += bool(info["visible"])
            steps += 1
            if terminated or truncated:
                break
        env.close()
    return seen / steps


def ours(url: str, budget: int, base: str, out: Path) -> dict[str, Any]:
    config = TrainConfig(
        sims=[url],
        envs=1,
        steps=budget,
        out=out,
        seed=0,
        threads=1,
        checkpoint_every=budget,
        log_every=max(1, budget // 5),
        tensorboard=False,
        progress=False,
        env=LEARN_CONFIG,
        ddpg=ddpg_config(budget, base),
    )
    start = time.perf_counter()
    summary = Trainer(config).train()
    wall = time.perf_counter() - start
    policy = load_policy(str(out / POLICY_NAME))
    return {
        "wall_s": round(wall, 1),
        "updates": summary["updates"],
        "updates_per_s": round(summary["updates"] / wall, 1),
        "tracking_accuracy": round(tracking_accuracy(policy.act, lambda: policy.reset(0)), 3),
    }


class ScaledReward(gym.RewardWrapper[np.ndarray, np.ndarray]):
    """What our learner's critic sees: (r + offset) x scale (``DDPGConfig``)."""

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray], offset: float, scale: float) -> None:
        super().__init__(env)
        self.offset, self.scale = offset, scale

    def reward(self, reward: Any) -> float:
        return (float(reward) + self.offset) * self.scale


def stable_baselines(url: str, budget: int, algo: str) -> dict[str, Any]:
    try:
        import stable_baselines3 as sb3
        from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
    except ImportError:
        return {"skipped": "Stable-Baselines3 is not installed: pip install -e '.[peers]'"}
    cfg = ddpg_config(budget, "none")
    env = ScaledReward(RemoteChaseEnv(url, LEARN_CONFIG), cfg.reward_offset, cfg.reward_scale)
    noise = OrnsteinUhlenbeckActionNoise(
        mean=np.zeros(4), sigma=cfg.ou_sigma * np.ones(4), theta=cfg.ou_theta
    )
    cls = sb3.DDPG if algo == "ddpg" else sb3.TD3
    model = cls(
        "MlpPolicy",
        env,
        learning_rate=cfg.critic_lr,
        buffer_size=cfg.buffer_size,
        learning_starts=cfg.warmup_steps,
        batch_size=cfg.batch_size,
        tau=cfg.tau,
        gamma=cfg.gamma,
        action_noise=noise,
        policy_kwargs={"net_arch": list(cfg.hidden)},
        seed=0,
        device="cpu",
    )
    start = time.perf_counter()
    model.learn(total_timesteps=budget)
    wall = time.perf_counter() - start
    env.close()

    def act(states: np.ndarray) -> np.ndarray:
        action, _ = model.predict(states, deterministic=True)
        return np.asarray(action)

    updates = int(model._n_updates)
    return {
        "wall_s": round(wall, 1),
        "updates": updates,
        "updates_per_s": round(updates / wall, 1),
        "tracking_accuracy": round(tracking_accuracy(act, lambda: None), 3),
        "note": "one learning rate for actor and critic (SB3 has one); critic delay and "
        "target noise are TD3's own"
        if algo == "td3"
        else "one learning rate for both",
    }


def learners(budget: int) -> dict[str, Any]:
    torch.set_num_threads(1)  # as our trainer runs beside a sim on the same cores
    rows: dict[str, Any] = {}
    with LocalSimServer() as url, tempfile.TemporaryDirectory() as scratch:
        rows["ours_ddpg_residual_pid"] = ours(url, budget, "pid", Path(scratch) / "pid")
        rows["ours_ddpg_plain"] = ours(url, budget, "none", Path(scratch) / "plain")
        rows["sb3_ddpg"] = stable_baselines(url, budget, "ddpg")
        rows["sb3_td3"] = stable_baselines(url, budget, "td3")
    return {"budget_transitions": budget, "eval_episodes": len(EVAL_SEEDS), **rows}


# ---- (c) detectors -----------------------------------------------------------------------------


CLASSICAL_KERNEL_PX = 5
CLASSICAL_MIN_RESPONSE = 25
"""Picked on the validation split (detection rate against false alarms over a grid of
kernel 5-15 px, Otsu or fixed levels, largest or strongest blob); never on test."""


def classical_box(rgb: np.ndarray) -> Box | None:
    """The largest small blob darker or brighter than its surroundings, or None.

    Black-hat (closing minus image) lifts small dark things, top-hat (image minus
    opening) small bright ones, against a background smoother than the kernel; the
    mask keeps pixels above half the strongest response, and the largest contour's
    box, half a pixel wider each side (pixel centres to edges), is the answer.
    """
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    side = CLASSICAL_KERNEL_PX
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side))
    blackhat = cv2.morphologyEx(gray, cv2.MORPH_BLACKHAT, kernel)
    tophat = cv2.morphologyEx(gray, cv2.MORPH_TOPHAT, kernel)
    response = cv2.max(blackhat, tophat)
    peak = int(response.max())
    if peak < CLASSICAL_MIN_RESPONSE:
        return None
    level = max(CLASSICAL_MIN_RESPONSE, peak // 2)
    _, mask = cv2.threshold(response, level, 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    x, y, w, h = cv2.boundingRect(max(contours, key=cv2.contourArea))
    return (x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5)


def score(boxes: list[Box | None], truths: list[list[Box]], seconds: float) -> dict[str, Any]:
    visible = [(b, t) for b, t in zip(boxes, truths, strict=True) if t]
    empty = [b for b, t in zip(boxes, truths, strict=True) if not t]
    hits = sum(b is not None and max(iou(b, x) for x in t) >= 0.5 for b, t in visible)
    return {
        "detection_rate": round(hits / max(1, len(visible)), 3),
        "false_alarm_rate": round(sum(b is not None for b in empty) / max(1, len(empty)), 3),
        "ms_per_frame": round(seconds / max(1, len(boxes)) * 1e3, 3),
    }


def detectors(data: Path, weights: Path | None, frames: int) -> dict[str, Any]:
    if not (data / "meta" / "test.jsonl").exists():
        return {"skipped": f"no dataset at {data}: make detector (or chaser detector dataset)"}
    if weights is None or not weights.exists():
        return {"skipped": "no trained detector weights: pass --weights or ship them"}
    torch.set_num_threads(1)
    split = YoloDataset(data, "test")
    count = min(frames, len(split))
    images = [split.image(i) for i in range(count)]
    truths = [split.boxes(i) for i in range(count)]
    detector = Detector(load_weights(weights))
    start = time.perf_counter()
    ours_boxes: list[Box | None] = []
    for image in images:
        found = detector.detect(image)
        ours_boxes.append(found[0].box() if found else None)
    ours_s = time.perf_counter() - start
    start = time.perf_counter()
    classical = [classical_box(image) for image in images]
    classical_s = time.perf_counter() - start
    return {
        "frames": count,
        "frames_with_drone": sum(bool(t) for t in truths),
        "weights": str(weights),
        "ours_cnn": score(ours_boxes, truths, ours_s),
        "opencv_morphology_contours": score(classical, truths, classical_s),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500, help="(a): steps per env")
    parser.add_argument("--budget", type=int, default=5000, help="(b): transitions per learner")
    parser.add_argument("--data", type=Path, default=Path("data/detector"))
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--frames", type=int, default=2000, help="(c): test frames")
    parser.add_argument("--only", choices=["stepping", "learners", "detectors"], default=None)
    args = parser.parse_args()
    report: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        }
    }
    if args.only in (None, "stepping"):
        report["stepping"] = stepping(args.steps)
    if args.only in (None, "detectors"):
        report["detectors"] = detectors(args.data, args.weights, args.frames)
    if args.only in (None, "learners"):
        report["learners"] = learners(args.budget)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
