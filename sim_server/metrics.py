"""Prometheus metrics of one sim server (its own registry, so apps never collide)."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


class SimMetrics:
    def __init__(self, envs_active: Callable[[], int], envs_reaped: Callable[[], int]) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "chaser_sim_requests",
            "HTTP requests by route and status",
            ["route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "chaser_sim_request_seconds",
            "Request handling time by route",
            ["route"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.steps = Counter(
            "chaser_sim_env_steps", "Control steps taken, all envs", registry=self.registry
        )
        self.episodes = Counter(
            "chaser_sim_episodes", "Episodes started, all envs", registry=self.registry
        )
        active = Gauge("chaser_sim_envs_active", "Envs alive now", registry=self.registry)
        active.set_function(lambda: float(envs_active()))
        reaped = Gauge(
            "chaser_sim_envs_reaped", "Idle envs closed by the TTL so far", registry=self.registry
        )
        reaped.set_function(lambda: float(envs_reaped()))

    def observe(self, route: str, status: int, seconds: float) -> None:
        self.requests.labels(route, str(status)).inc()
        self.latency.labels(route).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
