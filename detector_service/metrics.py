"""Prometheus metrics of one detector worker (its own registry, so apps never collide).

With several worker processes each keeps its own counts and ``/metrics`` shows the
worker that answered (its pid is the ``worker`` gauge): scrape per instance, or run
one worker with more threads (the default) when exact counts matter.
"""

from __future__ import annotations

import os

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


class DetectorMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "chaser_detector_requests",
            "HTTP requests by route and status",
            ["route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "chaser_detector_request_seconds",
            "Request handling time by route",
            ["route"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.inference = Histogram(
            "chaser_detector_inference_seconds",
            "Model time per call (one frame or one batch)",
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.frames = Counter(
            "chaser_detector_frames", "Frames run through the model", registry=self.registry
        )
        self.boxes = Counter(
            "chaser_detector_boxes", "Boxes returned, all frames", registry=self.registry
        )
        worker = Gauge(
            "chaser_detector_worker", "pid of the answering worker", registry=self.registry
        )
        worker.set_function(lambda: float(os.getpid()))

    def observe(self, route: str, status: int, seconds: float) -> None:
        self.requests.labels(route, str(status)).inc()
        self.latency.labels(route).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
