"""The live view: each env's latest step, kept for ``GET /v1/view`` and the ``/view`` page.

The app records the reply of every reset and step here (a reference, no copy: a few
hundred bytes per env), so the page can show the reward terms and boxes of the step
the trainer just took without stepping anything itself. Envs deleted or reaped
drop out at the next snapshot. The page's HTML is a static asset; it holds no data
and fetches everything with the token the user gives it, so serving it needs none.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import resources

from shared_schemas.config import EnvConfig
from shared_schemas.sim import ResetResponse, StepResult
from shared_schemas.view import ViewEnv, ViewSnapshot

VIEW_PATH = "/view"


def page() -> bytes:
    """The ``/view`` page (``sim_server/assets/view.html``)."""
    return resources.files("sim_server").joinpath("assets/view.html").read_bytes()


@dataclass(frozen=True, slots=True)
class Latest:
    config: EnvConfig
    reply: StepResult | ResetResponse


class LiveView:
    """The latest reply of each env, safe to share between the server's threads."""

    def __init__(self) -> None:
        self._latest: dict[str, Latest] = {}
        self._lock = threading.Lock()

    def record(self, env_id: str, config: EnvConfig, reply: StepResult | ResetResponse) -> None:
        with self._lock:
            self._latest[env_id] = Latest(config, reply)

    def forget(self, env_id: str) -> None:
        with self._lock:
            self._latest.pop(env_id, None)

    def snapshot(self, live: Iterable[str]) -> ViewSnapshot:
        """The ``live`` envs (the registry's) that have a recorded reply, by id."""
        alive = set(live)
        with self._lock:
            for gone in set(self._latest) - alive:
                del self._latest[gone]
            latest = dict(self._latest)
        rows = []
        for env_id in sorted(latest):
            config, reply = latest[env_id].config, latest[env_id].reply
            info = reply.info
            step = reply if isinstance(reply, StepResult) else None
            rows.append(
                ViewEnv(
                    env_id=env_id,
                    scenario=info.scenario,
                    observation_mode=config.observation_mode,
                    width=config.camera.width,
                    height=config.camera.height,
                    episode=info.episode,
                    step=info.step,
                    reward=step.reward if step else None,
                    reward_terms=step.reward_terms if step else None,
                    true_box=info.true_box,
                    observed_box=info.observed_box,
                    detection_confidence=info.detection_confidence,
                    visible=info.visible,
                    distance_m=info.distance_m,
                )
            )
        return ViewSnapshot(envs=rows)
