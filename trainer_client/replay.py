"""The uniform replay buffer of DDPG: a fixed-size ring of transitions in numpy arrays.

``(s, a, r, s', terminated)``: ``terminated`` (the task ended the episode) stops
the bootstrap; a truncated episode (the step limit) is stored as not terminated,
so its last state is still valued by the critic.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class ReplayBuffer:
    def __init__(self, capacity: int, state_shape: tuple[int, ...], action_size: int) -> None:
        self.capacity = capacity
        self.states = np.zeros((capacity, *state_shape), dtype=np.float32)
        self.actions = np.zeros((capacity, action_size), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_states = np.zeros((capacity, *state_shape), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.size = 0
        self.cursor = 0

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_states: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Add a batch of transitions (one per env), overwriting the oldest when full."""
        n = len(rewards)
        index = (self.cursor + np.arange(n)) % self.capacity
        self.states[index] = states
        self.actions[index] = actions
        self.rewards[index] = rewards
        self.next_states[index] = next_states
        self.terminated[index] = terminated
        self.cursor = int((self.cursor + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """A minibatch drawn uniformly with replacement: (s, a, r, s', terminated)."""
        index = rng.integers(0, self.size, size=batch)
        return (
            self.states[index],
            self.actions[index],
            self.rewards[index],
            self.next_states[index],
            self.terminated[index],
        )

    def state_dict(self) -> dict[str, Any]:
        n = self.size
        return {
            "capacity": self.capacity,
            "size": n,
            "cursor": self.cursor,
            "states": self.states[:n].copy(),
            "actions": self.actions[:n].copy(),
            "rewards": self.rewards[:n].copy(),
            "next_states": self.next_states[:n].copy(),
            "terminated": self.terminated[:n].copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"checkpoint buffer holds {state['capacity']} transitions, this one {self.capacity}"
            )
        n = int(state["size"])
        self.size, self.cursor = n, int(state["cursor"])
        for name in ("states", "actions", "rewards", "next_states", "terminated"):
            getattr(self, name)[:n] = state[name]
