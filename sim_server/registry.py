"""The envs of one server process: ids, per-env locks, the cap and idle reaping.

Every env has its own lock, so concurrent requests to one env are serialised
and never interleave a reset with a step, while requests to different envs
proceed independently. The registry's own lock guards only the id table.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

from shared_schemas.config import EnvConfig
from shared_schemas.sim import EnvSummary
from sim_server.env import ChaseEnv
from sim_server.errors import CapacityExceeded, EnvNotFound


@dataclass
class EnvSlot:
    env_id: str
    env: ChaseEnv
    last_used: float
    lock: threading.Lock = field(default_factory=threading.Lock)
    closed: bool = False


class EnvRegistry:
    def __init__(
        self,
        max_envs: int,
        ttl_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_envs = max_envs
        self.ttl_s = ttl_s
        self.clock = clock
        self._slots: dict[str, EnvSlot] = {}
        self._reserved = 0
        self._lock = threading.Lock()
        self.reaped_total = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._slots)

    def create(self, config: EnvConfig) -> EnvSlot:
        """A new env; the cap counts envs being built too, so racing creates cannot exceed it."""
        with self._lock:
            if len(self._slots) + self._reserved >= self.max_envs:
                raise CapacityExceeded(
                    f"this server holds its maximum of {self.max_envs} envs; "
                    "delete one or use another server"
                )
            self._reserved += 1
        try:
            env = ChaseEnv(config)
        finally:
            with self._lock:
                self._reserved -= 1
        slot = EnvSlot(secrets.token_hex(8), env, self.clock())
        with self._lock:
            self._slots[slot.env_id] = slot
        return slot

    def get(self, env_id: str) -> EnvSlot:
        with self._lock:
            slot = self._slots.get(env_id)
        if slot is None:
            raise EnvNotFound(env_id)
        return slot

    @contextmanager
    def use(self, env_id: str) -> Iterator[ChaseEnv]:
        """Hold one env's lock for a request."""
        with self.use_many([env_id]) as envs:
            yield envs[0]

    @contextmanager
    def use_many(self, env_ids: list[str]) -> Iterator[list[ChaseEnv]]:
        """Hold the locks of several envs (taken in id order, so no two batches deadlock)."""
        slots = {env_id: self.get(env_id) for env_id in env_ids}
        with ExitStack() as stack:
            for env_id in sorted(slots):
                slot = slots[env_id]
                stack.enter_context(slot.lock)
                if slot.closed:
                    raise EnvNotFound(env_id)
            try:
                yield [slots[env_id].env for env_id in env_ids]
            finally:
                now = self.clock()
                for slot in slots.values():
                    slot.last_used = now

    def delete(self, env_id: str) -> None:
        with self._lock:
            slot = self._slots.pop(env_id, None)
        if slot is None:
            raise EnvNotFound(env_id)
        with slot.lock:
            slot.closed = True
            slot.env.close()

    def summaries(self) -> list[EnvSummary]:
        now = self.clock()
        with self._lock:
            slots = list(self._slots.values())
        return [
            EnvSummary(
                env_id=s.env_id,
                scenario=s.env.scenario,
                episode=s.env.episode,
                step=s.env.step_count,
                idle_s=max(0.0, now - s.last_used),
            )
            for s in slots
        ]

    def reap(self) -> list[str]:
        """Close envs idle longer than the TTL; a busy env (lock held) is never reaped."""
        now = self.clock()
        with self._lock:
            idle = [s for s in self._slots.values() if now - s.last_used > self.ttl_s]
        reaped = []
        for slot in idle:
            if not slot.lock.acquire(blocking=False):
                continue
            try:
                if self.clock() - slot.last_used <= self.ttl_s or slot.closed:
                    continue
                with self._lock:
                    self._slots.pop(slot.env_id, None)
                slot.closed = True
                slot.env.close()
                reaped.append(slot.env_id)
            finally:
                slot.lock.release()
        self.reaped_total += len(reaped)
        return reaped

    def close(self) -> None:
        with self._lock:
            slots = list(self._slots.values())
            self._slots.clear()
        for slot in slots:
            with slot.lock:
                slot.closed = True
                slot.env.close()


class Reaper:
    """A background thread that reaps idle envs every ``interval_s`` until stopped."""

    def __init__(self, registry: EnvRegistry, interval_s: float) -> None:
        self.registry = registry
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="env-reaper", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.registry.reap()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
