"""Ornstein–Uhlenbeck exploration noise (paper §5.1, eq. 12), one process per env.

dx = θ(μ − x)·dt + σ·√dt·N(0, 1): temporally correlated, so a drone pushed one way
keeps going that way for a while instead of jittering in place. σ may decay
linearly over training (the paper starts "with high exploration noise").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class OUNoise:
    def __init__(
        self,
        num_envs: int,
        size: int,
        rng: np.random.Generator,
        theta: float = 0.15,
        sigma: float = 0.2,
        mu: float = 0.0,
        dt: float = 1.0,
    ) -> None:
        self.theta, self.sigma, self.mu, self.dt = theta, sigma, mu, dt
        self.rng = rng
        self.x = np.full((num_envs, size), mu, dtype=np.float64)

    def sample(self) -> np.ndarray:
        """Advance every process one step and return the (num_envs, size) noise."""
        dx = self.theta * (self.mu - self.x) * self.dt
        dx += self.sigma * math.sqrt(self.dt) * self.rng.standard_normal(self.x.shape)
        self.x += dx
        return self.x.copy()

    def reset(self, env: int) -> None:
        """A new episode in ``env`` starts its process at the mean."""
        self.x[env] = self.mu

    def state_dict(self) -> dict[str, Any]:
        return {"x": self.x.copy(), "sigma": self.sigma}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.x[:] = state["x"]
        self.sigma = float(state["sigma"])
