"""``RemoteChaseEnv``: the sim server's env as a ``gymnasium.Env`` on the client side.

The same spaces and the same ``reset``/``step`` contract as the in-process
``sim_server.env.ChaseEnv``, so anything written for one (wrappers, ``check_env``, a
user's own agent) runs against a server on another host unchanged. ``info`` holds
the server's ``StepInfo`` fields and the reward terms; the whole last reply is
``env.last``.
"""

from __future__ import annotations

import logging
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from shared_schemas.config import EnvConfig
from shared_schemas.sim import EnvCreated, ResetResponse, SpaceSpec, StepResult
from trainer_client.sim_client import RetryPolicy, SimClient, SimUnavailable

log = logging.getLogger(__name__)


def gym_box(spec: SpaceSpec) -> gym.spaces.Box:
    low = np.asarray(spec.low, dtype=np.float32).reshape(spec.shape)
    high = np.asarray(spec.high, dtype=np.float32).reshape(spec.shape)
    return gym.spaces.Box(low, high, dtype=np.float32)


def state_array(result: ResetResponse | StepResult) -> np.ndarray:
    """The (history, 8) state of a reply as float32, oldest observation first."""
    return np.asarray(result.state, dtype=np.float32)


def result_info(result: ResetResponse | StepResult) -> dict[str, Any]:
    """Gym ``info``: the step's ground truth and, after a step, the reward terms."""
    # The env's episode counter stays out: two identical episodes must look identical.
    info: dict[str, Any] = result.info.model_dump(exclude={"episode"})
    if isinstance(result, StepResult):
        info["reward_terms"] = result.reward_terms.model_dump()
    return info


class RemoteChaseEnv(gym.Env[np.ndarray, np.ndarray]):
    """One env on a sim server; the env is created on construction, deleted on ``close``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012

    def __init__(
        self,
        url: str,
        config: EnvConfig | None = None,
        timeout_s: float = 30.0,
        retry: RetryPolicy | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.client = SimClient(url, timeout_s=timeout_s, retry=retry)
        self.created: EnvCreated = self.client.create_env(config or EnvConfig())
        self.env_id = self.created.env_id
        self.config = self.created.config
        self.observation_space = gym_box(self.created.observation_space)
        self.action_space = gym_box(self.created.action_space)
        self.render_mode = render_mode
        self.last: ResetResponse | StepResult | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """``options``: ``scenario`` and ``waypoints`` for this episode, as on the server."""
        super().reset(seed=seed)
        options = options or {}
        reply = self.client.reset(
            self.env_id,
            seed=seed,
            scenario=options.get("scenario"),
            waypoints=options.get("waypoints"),
        )
        self.last = reply
        return state_array(reply), result_info(reply)

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        # float() turns numpy scalars into the strict JSON floats the server expects;
        # the clip keeps float32 rounding from leaving [-1, 1].
        values = [float(v) for v in np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)]
        reply = self.client.step(self.env_id, values)
        self.last = reply
        return (
            state_array(reply),
            reply.reward,
            reply.terminated,
            reply.truncated,
            result_info(reply),
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        import cv2

        png = self.client.render(self.env_id, fmt="png")
        bgr = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"env {self.env_id}: the server's frame is not a PNG")
        return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))

    def close(self) -> None:
        try:
            self.client.delete_env(self.env_id)
        except SimUnavailable as exc:
            log.info("env %s not deleted, its server is gone: %s", self.env_id, exc)
        finally:
            self.client.close()
        super().close()
