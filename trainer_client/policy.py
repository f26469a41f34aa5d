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

POLICY_FORMAT = "chaser-policy/1"
SHIPPED_POLICY = Path(__file__).parent / "policies" / "shipped.pt"


class PolicyError(Exception):
    """A policy file is missing, unreadable or not a chaser policy."""


class Controller(Protocol):
    name: str

    def reset(self, env: int) -> None: ...

    def act(self, states: np.ndarray) -> np.ndarray: ...

    def value(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        """Q(s, a) in reward units, or ``None`` for a controller without a critic."""


class ActorController:
    """The trained actor μ(s), deterministic (no exploration noise)."""

    def __init__(
        self,
        actor: Actor,
        meta: dict[str, Any],
        critic: Critic | None = None,
        reward_scale: float = 1.0,
        name: str = "ddpg",
    ) -> None:
        self.actor = actor.eval()
        self.critic = critic.eval() if critic is not None else None
        self.reward_scale = reward_scale
        self.meta = meta
        self.name = name

    def reset(self, env: int) -> None:
        """The actor is memoryless beyond the stacked state."""

    @torch.no_grad()
    def act(self, states: np.ndarray) -> np.ndarray:
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        return self.actor(s).numpy().astype(np.float64)

    @torch.no_grad()
    def value(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        if self.critic is None:
            return None
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        a = torch.as_tensor(np.asarray(actions, dtype=np.float32))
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
        data = checkpoint.load(path)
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
    return ActorController(actor, data, critic, float(data.get("reward_scale", 1.0)))
