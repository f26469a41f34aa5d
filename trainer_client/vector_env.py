"""Many envs spread over many sim servers, stepped as one batch per server, in parallel.

``RemoteVectorEnv`` is a ``gymnasium.vector.VectorEnv`` with same-step autoreset:
when an env's episode ends, ``step`` returns the first state of its next episode
and puts the true last state in ``infos["final_obs"]`` (filled for every env, with
``infos["_final_obs"]`` marking the ended ones), so a learner stores
``(s, a, r, final_obs, terminated)`` and acts from the returned state.

Each server gets one worker thread and one keep-alive connection; a step is one
``POST /v1/step`` per server, all servers at once. Env *slots* have a home server
(slot i lives on server i mod n). When a server stops answering, its slots move to
the servers that are left (a new env and a fresh episode there; ``infos["lost"]``
marks the step whose transition does not exist), and the server is probed until it
answers again; slots go home at the end of their next episode. When a server
restarts and forgets its envs (404), they are re-created on it. Every such move is
kept in ``events`` for the trainer to report.

Evaluation uses the same class with ``autoreset=False``: each slot plays exactly
one episode per ``reset``, finished slots are no longer sent to their servers, and
``infos["active"]`` says which slots stepped. ``lanes`` gives slots the same seed
sequence, so two controllers can meet the same intruder trajectories.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import time
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from shared_schemas.config import EnvConfig
from shared_schemas.sim import EnvCreated, ResetResponse, StepResult
from trainer_client.remote_env import gym_box, state_array
from trainer_client.sim_client import RetryPolicy, SimClient, SimClientError, SimUnavailable

log = logging.getLogger(__name__)

NOT_FOUND = 404
SERVICE_UNAVAILABLE = 503
PROBE_INTERVAL_S = 2.0
"""Seconds between probes of a server that is down, unless a caller sets its own."""
OUTAGE_TIMEOUT_S = 300.0
"""Seconds to wait with every server down before ``AllSimsUnavailable``."""


class AllSimsUnavailable(Exception):
    """No sim server answered for longer than the configured outage timeout."""


def episode_seed(base_seed: int, slot: int, episode: int) -> int:
    """A reset seed per (run, slot, episode): reproducible and independent across slots."""
    state = np.random.SeedSequence([base_seed, slot, episode]).generate_state(2, np.uint32)
    return (int(state[0]) << 31 | int(state[1]) >> 1) & (2**63 - 1)


@dataclass
class VectorEvent:
    """A server failure, a move of env slots, or a server coming back."""

    time: float
    kind: str  # "server_down" | "server_up" | "env_moved" | "env_recreated"
    url: str
    detail: str

    def __str__(self) -> str:
        return f"{self.kind} {self.url}: {self.detail}"


@dataclass
class ServerLink:
    url: str
    client: SimClient
    alive: bool = True
    last_probe: float = 0.0


@dataclass
class Slot:
    index: int
    home: int
    server: int = -1
    env_id: str | None = None
    episodes: int = 0


class RemoteVectorEnv(gym.vector.VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` envs of one ``EnvConfig`` over the sim servers at ``urls``."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(
        self,
        urls: list[str],
        num_envs: int,
        config: EnvConfig | None = None,
        seed: int = 0,
        timeout_s: float = 30.0,
        retry: RetryPolicy | None = None,
        probe_interval_s: float = PROBE_INTERVAL_S,
        outage_timeout_s: float = OUTAGE_TIMEOUT_S,
        autoreset: bool = True,
        lanes: list[int] | None = None,
    ) -> None:
        if not urls:
            raise ValueError("at least one sim server URL is needed")
        if num_envs < 1:
            raise ValueError("num_envs must be at least 1")
        self.env_config = (config or EnvConfig()).model_copy(update={"seed": None})
        self.seed_base = seed
        self.num_envs = num_envs
        self.probe_interval_s = probe_interval_s
        self.outage_timeout_s = outage_timeout_s
        self.retry = retry or RetryPolicy()
        self.autoreset = autoreset
        if lanes is not None and len(lanes) != num_envs:
            raise ValueError(f"lanes: {len(lanes)} given for {num_envs} envs")
        self.lanes = lanes or list(range(num_envs))
        self.active = np.ones(num_envs, dtype=bool)
        self.servers = [ServerLink(u, SimClient(u, timeout_s, self.retry)) for u in urls]
        self.slots = [Slot(i, home=i % len(urls)) for i in range(num_envs)]
        self.events: list[VectorEvent] = []
        self.results: list[StepResult | ResetResponse | None] = [None] * num_envs
        self._pool = cf.ThreadPoolExecutor(len(urls), thread_name_prefix="sim")
        self._states: np.ndarray | None = None
        self._options: dict[str, Any] | None = None
        created = self._create_all()
        self.single_observation_space = gym_box(created.observation_space)
        self.single_action_space = gym_box(created.action_space)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)

    # ---- placement ------------------------------------------------------------------

    def _create_all(self) -> EnvCreated:
        """An env per slot, on its home server or, if that is down or full, elsewhere.

        At start-up there is no waiting: if no server answers, the URLs are likely wrong.
        """
        full: set[int] = set()
        created = [self._ensure_env(slot, full, wait=False) for slot in self.slots]
        first = next((c for c in created if c is not None), None)
        assert first is not None
        return first

    def _choose(self, slot: Slot, full: set[int], wait: bool) -> int:
        """Where the slot's env should live: home when it can, else where it is, else
        the least loaded server that answers and has room."""
        if slot.env_id is not None and self.servers[slot.server].alive:
            home = self.servers[slot.home]
            go_home = slot.server != slot.home and home.alive and slot.home not in full
            return slot.home if go_home else slot.server
        if self.servers[slot.home].alive and slot.home not in full:
            return slot.home
        return self._least_loaded(full, wait)

    def _ensure_env(self, slot: Slot, full: set[int], wait: bool = True) -> EnvCreated | None:
        """Give the slot an env on the server ``_choose`` picks; the creation reply if new."""
        while True:
            target = self._choose(slot, full, wait)
            if target == slot.server and slot.env_id is not None:
                return None
            self._drop(slot)
            try:
                created = self._place(slot, target)
            except SimUnavailable as exc:
                self._mark_down(target, exc.reason)
                continue
            except SimClientError as exc:
                if exc.status != SERVICE_UNAVAILABLE:
                    raise
                full.add(target)  # at its env cap: try the others
                continue
            if slot.episodes or wait:
                self._event(
                    "env_moved",
                    self.servers[target].url,
                    f"slot {slot.index} now env {slot.env_id}",
                )
            return created

    def _place(self, slot: Slot, server: int) -> EnvCreated:
        created = self.servers[server].client.create_env(self.env_config)
        slot.server, slot.env_id = server, created.env_id
        return created

    def _alive(self) -> list[int]:
        return [i for i, s in enumerate(self.servers) if s.alive]

    def _least_loaded(self, full: set[int], wait: bool = True) -> int:
        alive = self._alive()
        if not alive:
            if not wait:
                urls = ", ".join(s.url for s in self.servers)
                raise AllSimsUnavailable(f"no sim server answered at start-up: {urls}")
            alive = self._wait_for_any_server()
        alive = [i for i in alive if i not in full]
        if not alive:
            raise AllSimsUnavailable("every sim server that answers is at its env cap (503)")
        load = {i: 0 for i in alive}
        for slot in self.slots:
            if slot.server in load:
                load[slot.server] += 1
        return min(alive, key=lambda i: (load[i], i))

    def _event(self, kind: str, url: str, detail: str) -> None:
        event = VectorEvent(time.time(), kind, url, detail)
        self.events.append(event)
        log.warning("%s", event)

    def _mark_down(self, server: int, reason: str) -> None:
        link = self.servers[server]
        if link.alive:
            link.alive = False
            link.last_probe = time.monotonic()
            self._event("server_down", link.url, reason)

    def _probe(self, force: bool = False) -> None:
        """Ask the servers that are down whether they are back."""
        now = time.monotonic()
        for link in self.servers:
            if link.alive or (not force and now - link.last_probe < self.probe_interval_s):
                continue
            link.last_probe = now
            probe = SimClient(link.url, timeout_s=2.0, retry=RetryPolicy(attempts=1))
            try:
                probe.health()
            except (SimUnavailable, SimClientError):
                continue
            finally:
                probe.close()
            link.alive = True
            self._event("server_up", link.url, "answering again; slots return at episode end")

    def _wait_for_any_server(self) -> list[int]:
        deadline = time.monotonic() + self.outage_timeout_s
        while time.monotonic() < deadline:
            self._probe(force=True)
            if alive := self._alive():
                return alive
            time.sleep(min(self.probe_interval_s, max(0.0, deadline - time.monotonic())))
        urls = ", ".join(s.url for s in self.servers)
        raise AllSimsUnavailable(f"no sim server answered for {self.outage_timeout_s:g} s: {urls}")

    # ---- episodes -------------------------------------------------------------------

    def _reset_slot(self, slot: Slot, options: dict[str, Any] | None = None) -> ResetResponse:
        """Start the slot's next episode, on a working server (its home when it can)."""
        full: set[int] = set()
        while True:
            self._ensure_env(slot, full)
            assert slot.env_id is not None
            target = slot.server
            seed = episode_seed(self.seed_base, self.lanes[slot.index], slot.episodes)
            opts = options or {}
            try:
                reply = self.servers[target].client.reset(
                    slot.env_id,
                    seed=seed,
                    scenario=opts.get("scenario"),
                    waypoints=opts.get("waypoints"),
                )
            except SimUnavailable as exc:
                self._mark_down(target, exc.reason)
                slot.env_id = None
                continue
            except SimClientError as exc:
                if exc.status != NOT_FOUND:
                    raise
                self._event("env_recreated", self.servers[target].url, f"slot {slot.index}")
                slot.env_id = None
                continue
            slot.episodes += 1
            self.results[slot.index] = reply
            return reply

    def _drop(self, slot: Slot) -> None:
        """Delete the slot's env on a live server (best effort: it is reaped anyway)."""
        if slot.env_id is None or slot.server < 0 or not self.servers[slot.server].alive:
            return
        try:
            self.servers[slot.server].client.delete_env(slot.env_id)
        except (SimUnavailable, SimClientError) as exc:
            log.info("env %s not deleted: %s", slot.env_id, exc)
        slot.env_id = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode in every env; ``seed`` re-bases the per-episode seeds."""
        if seed is not None:
            self.seed_base = seed
            for slot in self.slots:
                slot.episodes = 0
        self._options = options
        states = [state_array(self._reset_slot(slot, options)) for slot in self.slots]
        self._states = np.stack(states)
        self.active[:] = True
        return self._states.copy(), {}

    # ---- stepping -------------------------------------------------------------------

    def _step_server(self, server: int, items: dict[str, list[float]]) -> dict[str, StepResult]:
        reply = self.servers[server].client.step_batch(items)
        return {r.env_id: r for r in reply.results}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._states is None:
            raise RuntimeError("reset the vector env before stepping it")
        self._probe()
        acts = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        by_server: dict[int, dict[str, list[float]]] = {}
        for slot in self.slots:
            if not self.active[slot.index]:
                continue
            assert slot.env_id is not None
            by_server.setdefault(slot.server, {})[slot.env_id] = [
                float(v) for v in acts[slot.index]
            ]
        futures = {
            s: self._pool.submit(self._step_server, s, items) for s, items in by_server.items()
        }
        cf.wait(futures.values())  # no request still in flight if one of them raises
        replies: dict[str, StepResult] = {}
        failed: set[int] = set()
        for server, future in futures.items():
            try:
                replies.update(future.result())
            except SimUnavailable as exc:
                self._mark_down(server, exc.reason)
                failed.add(server)
            except SimClientError as exc:
                if exc.status != NOT_FOUND:
                    raise
                self._event("env_recreated", self.servers[server].url, "server forgot its envs")
                failed.add(server)

        n = self.num_envs
        states = np.empty_like(self._states)
        final = np.empty_like(self._states)
        rewards = np.zeros(n, dtype=np.float64)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        lost = np.zeros(n, dtype=bool)
        stepped = self.active.copy()
        for slot in self.slots:
            i = slot.index
            if not stepped[i]:
                states[i] = final[i] = self._states[i]
                continue
            if slot.server in failed:
                lost[i] = True
                slot.env_id = None  # its server is down, or restarted and forgot it
                reply = self._reset_slot(slot, self._options)
                states[i] = final[i] = state_array(reply)
                continue
            assert slot.env_id is not None
            result = replies[slot.env_id]
            self.results[i] = result
            final[i] = state_array(result)
            rewards[i] = result.reward
            terminated[i] = result.terminated
            truncated[i] = result.truncated
            if not (result.terminated or result.truncated):
                states[i] = final[i]
            elif self.autoreset:
                states[i] = state_array(self._reset_slot(slot, self._options))
                self.results[i] = result  # the step's own reply, for metrics
            else:
                states[i] = final[i]
                self.active[i] = False
        self._states = states
        infos = {
            "final_obs": final,
            "_final_obs": terminated | truncated,
            "lost": lost,
            "active": stepped,
        }
        return states.copy(), rewards, terminated, truncated, infos

    def render(self, index: int, fmt: str = "png", boxes: bool = True) -> bytes:  # type: ignore[override]
        """The current frame of slot ``index`` as PNG or JPEG bytes."""
        slot = self.slots[index]
        assert slot.env_id is not None
        return self.servers[slot.server].client.render(slot.env_id, fmt=fmt, boxes=boxes)

    # ---- resume and shutdown ----------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Per-slot episode counters: a resumed run continues the same seed sequence."""
        return {"seed": self.seed_base, "episodes": [s.episodes for s in self.slots]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.seed_base = int(state["seed"])
        for slot, episodes in zip(self.slots, state["episodes"], strict=False):
            slot.episodes = int(episodes)

    def close_extras(self, **kwargs: Any) -> None:
        self._pool.shutdown(wait=True)  # first: the connections are not shared across threads
        for slot in self.slots:
            self._drop(slot)
        for link in self.servers:
            link.client.close()
