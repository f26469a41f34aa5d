"""The actor μ(s|θμ) and the critic Q(s,a|θQ) of DDPG (paper §5.1–5.2).

Both see the state through the same fixed ``StateScaler``: the box corners move
from [0, 1] to [-1, 1], speeds are divided by a typical speed and the heading by π,
so every input is of order one. The scaler is a module buffer, saved with the
weights, so a shipped policy carries its own input convention.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from shared_schemas.sim import ACTION_SIZE, OBSERVATION_SIZE

TYPICAL_SPEED_MPS = 10.0


class StateScaler(nn.Module):
    """(history, 8) states → flat, order-one features."""

    shift: torch.Tensor
    scale: torch.Tensor

    def __init__(self, history: int) -> None:
        super().__init__()
        shift = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
        scale = torch.tensor([0.5] * 4 + [TYPICAL_SPEED_MPS] * 3 + [math.pi])
        self.register_buffer("shift", shift.repeat(history))
        self.register_buffer("scale", scale.repeat(history))
        self.history = history

    @property
    def size(self) -> int:
        return self.history * OBSERVATION_SIZE

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        flat = state.reshape(state.shape[0], -1)
        return (flat - self.shift) / self.scale


def mlp(sizes: list[int]) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return layers


def small_init(layer: nn.Linear, bound: float = 3e-3) -> nn.Linear:
    """Near-zero last layer (Lillicrap et al. 2016): first actions and values ~0."""
    nn.init.uniform_(layer.weight, -bound, bound)
    nn.init.uniform_(layer.bias, -bound, bound)
    return layer


class Actor(nn.Module):
    """μ(s): the deterministic policy, actions in [-1, 1]^4 by a tanh."""

    def __init__(self, history: int, hidden: list[int]) -> None:
        super().__init__()
        self.scaler = StateScaler(history)
        self.body = nn.Sequential(*mlp([self.scaler.size, *hidden]))
        self.head = small_init(nn.Linear(hidden[-1], ACTION_SIZE))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.body(self.scaler(state))))


class Critic(nn.Module):
    """Q(s, a): the action joins the state at the input."""

    def __init__(self, history: int, hidden: list[int]) -> None:
        super().__init__()
        self.scaler = StateScaler(history)
        self.body = nn.Sequential(*mlp([self.scaler.size + ACTION_SIZE, *hidden]))
        self.head = small_init(nn.Linear(hidden[-1], 1))

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.scaler(state), action], dim=1)
        return self.head(self.body(x)).squeeze(1)
