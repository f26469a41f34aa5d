"""``chaser train``: DDPG against sim servers over REST, with exact resume.

One loop iteration: the actor picks an action for every env (plus OU noise), the
vector env sends them to all servers at once, and *while the servers step* the
learner does its share of updates (``updates_per_step`` per transition): the HTTP
wait and the gradient steps overlap instead of adding up. The updates use the
buffer as it was before this step's transitions, so the run is deterministic given
the servers' replies.

A checkpoint holds everything a resumed run needs to continue exactly: networks,
targets, optimisers, the replay buffer, the noise processes, every random number
generator, the counters and the vector env's episode counters. Episodes in flight
on the servers cannot be saved; a resumed run starts fresh episodes.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import logging
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, Field

from shared_schemas.config import EnvConfig
from shared_schemas.sim import ACTION_SIZE, StepResult
from shared_schemas.version import PACKAGE_VERSION
from trainer_client import checkpoint
from trainer_client.ddpg import DDPG, DDPGConfig
from trainer_client.metrics import discounted_returns
from trainer_client.noise import OUNoise
from trainer_client.pid import PIDConfig, PIDController
from trainer_client.policy import POLICY_FORMAT
from trainer_client.replay import ReplayBuffer
from trainer_client.run_log import RunLog
from trainer_client.vector_env import (
    OUTAGE_TIMEOUT_S,
    PROBE_INTERVAL_S,
    AllSimsUnavailable,
    RemoteVectorEnv,
)

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
POLICY_NAME = "policy.pt"
CONFIG_NAME = "config.json"


class TrainConfig(BaseModel):
    """A training run: where the sims are, how long, and every hyper-parameter."""

    sims: list[str] = Field(min_length=1, description="sim server base URLs")
    envs: int = Field(4, ge=1, le=1024, description="envs in total, spread over the sims")
    steps: int = Field(200_000, ge=1, description="env transitions to train for")
    out: Path = Path("runs/train")
    seed: int = Field(0, ge=0)
    device: str = "cpu"
    threads: int = Field(
        1,
        ge=1,
        le=256,
        description="torch CPU threads; 1 is best beside a sim server on the same cores "
        "(two threads fighting a busy core slow updates tenfold)",
    )
    checkpoint_every: int = Field(10_000, ge=1, description="env transitions between saves")
    log_every: int = Field(1_000, ge=1, description="env transitions between train rows")
    probe_interval_s: float = Field(
        PROBE_INTERVAL_S,
        gt=0.0,
        le=600.0,
        description="seconds between probes of a sim server that is down: how soon a "
        "returning host is seen and gets its envs back (at their episode ends)",
    )
    outage_timeout_s: float = Field(
        OUTAGE_TIMEOUT_S,
        gt=0.0,
        description="seconds training waits with every sim server down before it stops",
    )
    tensorboard: bool = True
    progress: bool = True
    env: EnvConfig = EnvConfig()
    ddpg: DDPGConfig = DDPGConfig()


@dataclass
class EpisodeTally:
    """Running sums of one env's current episode."""

    reward: float = 0.0
    track: float = 0.0
    align: float = 0.0
    penalty: float = 0.0
    length: int = 0
    visible: int = 0
    rewards: list[float] = field(default_factory=list)
    values: list[float] = field(default_factory=list)

    def add(self, result: StepResult, value: float, offset: float) -> None:
        """``value`` is the critic's Q, which values ``reward + offset``."""
        self.reward += result.reward
        self.track += result.reward_terms.track
        self.align += result.reward_terms.align
        self.penalty += result.reward_terms.penalty
        self.length += 1
        self.visible += result.info.visible
        self.rewards.append(result.reward + offset)
        self.values.append(value)

    def value_error(self, gamma: float, tail_value: float) -> float:
        """Mean |G_t − Q(s_t, a_t)| over the episode, as ``metrics.value_error`` defines it.

        ``tail_value`` bootstraps a truncated episode's return with the critic's
        value of its last state; it is 0 after a termination.
        """
        if not self.rewards:
            return 0.0
        returns = discounted_returns(np.asarray(self.rewards), gamma, tail_value)
        return float(np.mean(np.abs(returns - np.asarray(self.values))))


class Trainer:
    """Owns the agent, the buffer, the noise, the counters and the vector env of one run."""

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        torch.set_num_threads(config.threads)
        self.rng = np.random.default_rng(config.seed)
        torch.manual_seed(config.seed)
        random.seed(config.seed)
        self.agent = DDPG(config.ddpg, config.env.history, config.device)
        state_shape = (config.env.history, 8)
        self.buffer = ReplayBuffer(config.ddpg.buffer_size, state_shape, ACTION_SIZE)
        self.noise = OUNoise(
            config.envs,
            ACTION_SIZE,
            self.rng,
            theta=config.ddpg.ou_theta,
            sigma=config.ddpg.ou_sigma,
        )
        pid = PIDConfig().model_copy(update={"dt": config.env.dt})
        self.base = PIDController(pid) if config.ddpg.base_controller == "pid" else None
        self.steps = 0
        self.episodes = 0
        self.update_credit = 0.0
        self.wall_s = 0.0
        self.vec: RemoteVectorEnv | None = None
        self._vec_state: dict[str, Any] | None = None
        self.resumed = False

    # ---- state ------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "version": PACKAGE_VERSION,
            "config": self.config.model_dump(mode="json"),
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "noise": self.noise.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "python_rng": random.getstate(),
            "steps": self.steps,
            "episodes": self.episodes,
            "update_credit": self.update_credit,
            "wall_s": self.wall_s,
            "vec": self.vec.state_dict() if self.vec else None,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        self.buffer.load_state_dict(state["buffer"])
        self.noise.load_state_dict(state["noise"])
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        random.setstate(state["python_rng"])
        self.steps = int(state["steps"])
        self.episodes = int(state["episodes"])
        self.update_credit = float(state["update_credit"])
        self.wall_s = float(state["wall_s"])
        self._vec_state = state.get("vec")
        self.resumed = True

    def save(self) -> None:
        """The checkpoint, the current policy, and a snapshot of it for learning curves."""
        out = self.config.out
        checkpoint.save_atomic(self.state_dict(), out / CHECKPOINT_NAME)
        policy = self.policy_file()
        checkpoint.save_atomic(policy, out / POLICY_NAME)
        checkpoint.save_atomic(policy, out / "snapshots" / f"policy_{self.steps:07d}.pt")

    def policy_file(self) -> dict[str, Any]:
        """Actor (and critic, for value errors), with what ``chaser eval --policy`` needs."""
        return {
            "format": POLICY_FORMAT,
            "actor": self.agent.actor.state_dict(),
            "critic": self.agent.critic.state_dict(),
            "history": self.config.env.history,
            "hidden": self.config.ddpg.hidden,
            "reward_scale": self.config.ddpg.reward_scale,
            "reward_offset": self.config.ddpg.reward_offset,
            "base": self.config.ddpg.base_controller,
            "pid": self.base.config.model_dump() if self.base is not None else None,
            "env": self.config.env.model_dump(mode="json"),
            "trained": {
                "steps": self.steps,
                "episodes": self.episodes,
                "updates": self.agent.updates,
                "wall_s": round(self.wall_s, 1),
                "seed": self.config.seed,
                "version": PACKAGE_VERSION,
            },
        }

    # ---- the loop ---------------------------------------------------------------------

    def noise_sigma(self) -> float:
        cfg = self.config.ddpg
        frac = min(1.0, self.steps / cfg.noise_decay_steps)
        return cfg.ou_sigma + frac * (cfg.ou_sigma_final - cfg.ou_sigma)

    def _updates_due(self, transitions: int) -> int:
        cfg = self.config.ddpg
        if len(self.buffer) < max(cfg.batch_size, cfg.warmup_steps):
            return 0
        self.update_credit += transitions * self.config.ddpg.updates_per_step
        due = int(self.update_credit)
        self.update_credit -= due
        return due

    def _act(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The command flown and the actor's share of it (what the buffer stores).

        Flown: clip(base(s) + μ(s) + OU noise); stored: flown − base(s), the residual
        actually applied after the clip (the whole action when there is no base).
        """
        base = self.base.act(states) if self.base is not None else np.zeros((len(states), 4))
        flown = np.clip(base + self.agent.act(states) + self.noise.sample(), -1.0, 1.0)
        return flown, flown - base

    def _learn(self, count: int) -> list[dict[str, float]]:
        batch = self.config.ddpg.batch_size
        warmup = self.config.ddpg.critic_warmup_updates
        return [
            self.agent.update(
                self.buffer.sample(batch, self.rng), actor=self.agent.updates >= warmup
            )
            for _ in range(count)
        ]

    def _new_episode(self, env: int) -> None:
        self.noise.reset(env)
        if self.base is not None:
            self.base.reset(env)

    def train(self) -> dict[str, Any]:
        """Run until ``config.steps`` transitions; returns a summary of the run."""
        cfg = self.config
        out = cfg.out
        out.mkdir(parents=True, exist_ok=True)
        (out / CONFIG_NAME).write_text(cfg.model_dump_json(indent=2))
        run_log = RunLog(
            out, tensorboard=cfg.tensorboard, resume_step=self.steps if self.resumed else None
        )
        self.vec = vec = RemoteVectorEnv(
            cfg.sims,
            cfg.envs,
            cfg.env,
            seed=cfg.seed,
            probe_interval_s=cfg.probe_interval_s,
            outage_timeout_s=cfg.outage_timeout_s,
        )
        if self._vec_state:
            vec.load_state_dict(self._vec_state)
        bar = _progress(cfg.steps, self.steps, cfg.progress)
        pool = cf.ThreadPoolExecutor(1, thread_name_prefix="step")
        tallies = [EpisodeTally() for _ in range(cfg.envs)]
        states, _ = vec.reset()
        for i in range(cfg.envs):
            self._new_episode(i)
        events_seen = 0
        losses: list[dict[str, float]] = []
        window_start, window_steps, window_updates = time.monotonic(), 0, 0
        last_log = self.steps
        last_save = self.steps
        returns: list[float] = []
        started = time.monotonic() - self.wall_s
        try:
            while self.steps < cfg.steps:
                self.noise.sigma = self.noise_sigma()
                flown, actions = self._act(states)
                values = self.agent.value(states, actions)
                pending = pool.submit(vec.step, flown)
                due = self._updates_due(cfg.envs)
                losses += self._learn(due)
                window_updates += due
                next_states, rewards, terminated, truncated, infos = pending.result()
                final, lost = infos["final_obs"], infos["lost"]
                keep = ~lost
                # The last step may carry more transitions than the plan has room for.
                room = cfg.steps - self.steps
                keep &= np.cumsum(keep) <= room
                self.buffer.add(
                    states[keep], actions[keep], rewards[keep], final[keep], terminated[keep]
                )
                self.steps += int(keep.sum())
                window_steps += int(keep.sum())
                done = terminated | truncated
                # The bootstrap of a cut episode's value error; rare, so only when needed.
                cut = truncated & ~terminated & keep
                tail_of: dict[int, float] = {}
                if cut.any():
                    tails = self.agent.value(final[cut], self.agent.act(final[cut]))
                    tail_of = dict(zip(np.flatnonzero(cut).tolist(), tails.tolist(), strict=True))
                for i in range(cfg.envs):
                    result = vec.results[i]
                    if not keep[i]:
                        tallies[i] = EpisodeTally()
                        self._new_episode(i)
                        continue
                    assert isinstance(result, StepResult)
                    tallies[i].add(result, float(values[i]), cfg.ddpg.reward_offset)
                    if done[i]:
                        self.episodes += 1
                        tail = tail_of.get(i, 0.0)
                        row = self._episode_row(tallies[i], i, result, tail, bool(terminated[i]))
                        run_log.row("episode", row)
                        returns.append(row["return"])
                        tallies[i] = EpisodeTally()
                        self._new_episode(i)
                states = next_states
                for event in vec.events[events_seen:]:
                    run_log.event(
                        {
                            "step": self.steps,
                            "kind": event.kind,
                            "url": event.url,
                            "detail": event.detail,
                            "time": event.time,
                        }
                    )
                    bar.write(f"[sim] {event}")
                events_seen = len(vec.events)
                bar.update(int(keep.sum()))
                self.wall_s = time.monotonic() - started
                if self.steps - last_log >= cfg.log_every:
                    elapsed = max(1e-9, time.monotonic() - window_start)
                    run_log.row(
                        "train",
                        self._train_row(losses, window_steps / elapsed, window_updates / elapsed),
                    )
                    recent = returns[-20:]
                    bar.set_postfix(
                        ret=f"{np.mean(recent):.0f}" if recent else "-",
                        sps=f"{window_steps / elapsed:.0f}",
                    )
                    losses, window_steps, window_updates = [], 0, 0
                    window_start = time.monotonic()
                    last_log = self.steps
                if self.steps - last_save >= cfg.checkpoint_every:
                    self.save()
                    last_save = self.steps
            self.save()
        except AllSimsUnavailable:
            self.save()  # keep what was learned since the last checkpoint, then give up
            raise
        finally:
            bar.close()
            pool.shutdown(wait=True)
            vec.close()
            run_log.close()
        summary = {
            "steps": self.steps,
            "episodes": self.episodes,
            "updates": self.agent.updates,
            "wall_s": round(self.wall_s, 1),
            "mean_return_last_20": float(np.mean(returns[-20:])) if returns else None,
            "sim_events": [str(e) for e in vec.events],
            "out": str(out),
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def _episode_row(
        self, tally: EpisodeTally, env: int, last: StepResult, tail: float, terminated: bool
    ) -> dict[str, Any]:
        return {
            "step": self.steps,
            "episode": self.episodes,
            "env": env,
            "scenario": last.info.scenario.value,
            "return": round(tally.reward, 3),
            "track": round(tally.track, 3),
            "align": round(tally.align, 3),
            "penalty": round(tally.penalty, 3),
            "length": tally.length,
            "visible_steps": tally.visible,
            "value_error": round(tally.value_error(self.config.ddpg.gamma, tail), 3),
            "terminated": int(terminated),
        }

    def _train_row(
        self, losses: list[dict[str, float]], steps_per_s: float, updates_per_s: float
    ) -> dict[str, Any]:
        def mean(key: str) -> float:
            values = [x[key] for x in losses if key in x]
            return float(np.mean(values)) if values else float("nan")

        return {
            "step": self.steps,
            "wall_s": round(self.wall_s, 1),
            "updates": self.agent.updates,
            "critic_loss": mean("critic_loss"),
            "actor_loss": mean("actor_loss"),
            "steps_per_s": round(steps_per_s, 1),
            "updates_per_s": round(updates_per_s, 1),
            "noise_sigma": round(self.noise.sigma, 4),
            "buffer": len(self.buffer),
        }


def _progress(total: int, done: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=done, disable=not enabled, unit="step", dynamic_ncols=True)


class RunExists(Exception):
    """A fresh run was asked for in a directory that holds one: resume it or move on."""


def run(config: TrainConfig, resume: bool = False) -> dict[str, Any]:
    """Start a run, or continue the one in ``config.out`` to its planned step count."""
    path = config.out / CHECKPOINT_NAME
    if path.exists() and not resume:
        raise RunExists(f"{config.out} holds a run: --resume to continue it, or another --out")
    if resume and path.exists():
        state = checkpoint.load(path)
        saved = TrainConfig.model_validate(state["config"])
        # The plan (steps, hyper-parameters, seed) is the saved one; only where the sims
        # are and how this process runs (threads, device, progress) may change.
        runtime = {"sims", "out", "threads", "device", "progress", "tensorboard"}
        config = saved.model_copy(update={k: getattr(config, k) for k in runtime})
        trainer = Trainer(config)
        trainer.load_state_dict(state)
        log.info("resuming %s at step %d of %d", path, trainer.steps, config.steps)
    else:
        trainer = Trainer(config)
    return trainer.train()
