"""Serving the detector with gunicorn: worker processes x threads, torch threads per worker.

The detector is stateless, so any number of worker processes can serve it; each
loads its own copy of the (small) model inside the worker and sets its own torch
intra-op thread count (``torch_threads``, default 1) before the first frame.
Defaults: **1 worker, 4 threads, 1 torch thread**. Torch releases the GIL inside
its kernels, so one worker's threads already run several inferences at once (one
core each), share one model and one ``/metrics`` view, and leave the other
cores to the sim workers that render the frames. One torch thread per inference
is also the fastest per core for frames this small: intra-op parallelism on a
160x120 frame costs more in synchronisation than it gains. Add ``--workers`` to
isolate crashes or to spread Python-side decoding over more cores.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from flask import Flask
from gunicorn.app.base import BaseApplication

from detector_service.model import load_weights
from detector_service.settings import DetectorServerSettings
from shared_schemas.request_ids import ACCESS_LOG_FORMAT, configure_logging


def gunicorn_options(settings: DetectorServerSettings) -> dict[str, Any]:
    return {
        "bind": f"{settings.host}:{settings.port}",
        "workers": settings.workers,
        "worker_class": "gthread",
        "threads": settings.threads,
        "keepalive": 75,  # the sim's detector mode holds one connection per env open
        "timeout": 60,
        "graceful_timeout": settings.graceful_timeout_s,
        "accesslog": "-" if settings.access_log else None,
        "access_log_format": ACCESS_LOG_FORMAT,
        "loglevel": "info",
        # gunicorn's control socket is one path per user: a sim server beside us would clash.
        "control_socket_disable": True,
    }


class DetectorGunicorn(BaseApplication):
    """Builds the app on first load inside each worker (never in the master)."""

    def __init__(self, options: dict[str, Any], factory: Callable[[], Flask]) -> None:
        self._options = options
        self._factory = factory
        self._app: Flask | None = None
        super().__init__()

    def load_config(self) -> None:
        for key, value in self._options.items():
            self.cfg.set(key, value)

    def load(self) -> Flask:
        if self._app is None:
            configure_logging()
            self._app = self._factory()
        return self._app


def serve(settings: DetectorServerSettings) -> None:
    """Check the weights load, then run until SIGINT/SIGTERM.

    The check runs here, before any fork, so a missing or foreign weights file is
    one clear ``WeightsError`` rather than every worker failing to boot.
    """
    load_weights(settings.weights)
    from detector_service.app import create_app

    DetectorGunicorn(gunicorn_options(settings), lambda: create_app(settings)).run()
