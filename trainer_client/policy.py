"""Controllers that fly the chaser from its state: a trained DDPG actor, or the PID.

Both evaluation and the MAVLink bridge drive a ``Controller``: ``act`` maps a batch
of (history, 8) states to actions in [-1, 1]^4, ``reset`` starts an env's episode.
A policy file (written by ``chaser train`` as ``policy.pt``) holds the actor's
weights with its input convention and what it was trained on; ``shipped`` names
the one committed in ``trainer_client/policies/``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from trainer_client import checkpoint
from trainer_client.networks import Actor, Critic
from trainer_client.pid import PIDConfig, PIDController

POLICY_FORMAT = "chaser-policy/1"
SHIPPED_POLICY = Path(__file__).parent / "policies" / "shipped.pt"
RECIPE = SHIPPED_POLICY.parent / "recipe.json"
"""The ``TrainConfig`` fields the shipped policy was trained with beyond the defaults."""


class PolicyError(Exception):
    """A policy file is missing, unreadable or not a chaser policy."""


class Controller(Protocol):
    name: str

    def reset(self, env: int) -> None: ...

    def act(self, states: np.ndarray) -> np.ndarray: ...

    def value(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        """Q(s, a) in the critic's reward units (the paper's plus the training offset),
        or ``None`` for a controller without a critic."""


class ActorController:
    """The trained actor μ(s), deterministic (no exploration noise).

    With a ``base`` controller (the PID a residual policy was trained on) the command
    is clip(base(s) + μ(s)), exactly as in training.
    """

    def __init__(
        self,
        actor: Actor,
        meta: dict[str, Any],
        critic: Critic | None = None,
        reward_scale: float = 1.0,
        base: PIDController | None = None,
        name: str = "ddpg",
    ) -> None:
        self.actor = actor.eval()
        self.base = base
        self._last_base: np.ndarray | None = None
        self.critic = critic.eval() if critic is not None else None
        self.reward_scale = reward_scale
        self.value_offset = 0.0  # the critic values reward + this (the training offset)
        self.meta = meta
        self.name = name

    def reset(self, env: int) -> None:
        """The actor is memoryless beyond the stacked state; a base PID is not."""
        if self.base is not None:
            self.base.reset(env)

    @property
    def last_base(self) -> np.ndarray | None:
        """The base controller's share of the last ``act``'s commands (before the clip);
        ``None`` without a base or before the first ``act``."""
        return self._last_base

    @torch.no_grad()
    def act(self, states: np.ndarray) -> np.ndarray:
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        residual = self.actor(s).numpy().astype(np.float64)
        if self.base is None:
            return residual
        self._last_base = self.base.act(states)
        return np.clip(self._last_base + residual, -1.0, 1.0)

    @torch.no_grad()
    def bootstrap_value(self, states: np.ndarray) -> np.ndarray | None:
        """Q(s, μ(s)) without flying: the base controller's memory is left alone."""
        if self.critic is None:
            return None
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        return self.critic(s, self.actor(s)).numpy().astype(np.float64) / self.reward_scale

    @torch.no_grad()
    def value(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        if self.critic is None:
            return None
        # The critic values the residual: what was flown minus the base's share of it.
        share = actions - self._last_base if self._last_base is not None else actions
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        a = torch.as_tensor(np.asarray(share, dtype=np.float32))
        return self.critic(s, a).numpy().astype(np.float64) / self.reward_scale


def resolve_policy_path(spec: str) -> Path:
    return SHIPPED_POLICY if spec == "shipped" else Path(spec)


def load_policy(spec: str) -> ActorController:
    """``spec``: a ``policy.pt`` path, a run directory, or ``shipped``."""
    path = resolve_policy_path(spec)
    if path.is_dir():
        path = path / "policy.pt"
    if not path.exists():
        raise PolicyError(f"no policy file at {path}")
    try:
        data = checkpoint.load(path, weights_only=True)
    except checkpoint.CheckpointError as exc:
        raise PolicyError(str(exc)) from exc
    if not isinstance(data, dict) or data.get("format") != POLICY_FORMAT:
        raise PolicyError(f"{path} is not a chaser policy file ({POLICY_FORMAT})")
    history, hidden = int(data["history"]), list(data["hidden"])
    actor = Actor(history, hidden)
    actor.load_state_dict(data["actor"])
    critic = None
    if "critic" in data:
        critic = Critic(history, hidden)
        critic.load_state_dict(data["critic"])
    base = None
    if data.get("base") == "pid":
        base = PIDController(PIDConfig.model_validate(data["pid"]))
    scale = float(data.get("reward_scale", 1.0))
    name = "ddpg+pid" if base is not None else "ddpg"  # a residual says what it is on
    controller = ActorController(actor, data, critic, scale, base, name=name)
    controller.value_offset = float(data.get("reward_offset", 0.0))
    return controller
