"""Serving the sim app with gunicorn: one process, many threads.

Envs live in the process's memory, so a sim server is exactly one worker
process; its threads let many clients (and the batched endpoint) share it.
PyBullet holds the GIL while it steps, so one server uses about one core:
scale out with more servers, not more processes per server.
"""

from __future__ import annotations

from typing import Any

from flask import Flask
from gunicorn.app.base import BaseApplication

from sim_server.app import create_app
from sim_server.settings import SimServerSettings


def gunicorn_options(settings: SimServerSettings) -> dict[str, Any]:
    return {
        "bind": f"{settings.host}:{settings.port}",
        "workers": 1,
        "worker_class": "gthread",
        "threads": settings.threads,
        "keepalive": 75,  # trainers hold their connections open between steps
        "timeout": 120,
        "graceful_timeout": 30,  # SIGTERM lets in-flight steps finish
        "accesslog": None,
        "loglevel": "info",
    }


class SimGunicorn(BaseApplication):
    """Builds the app on first load, inside the worker, so its reaper thread lives there."""

    def __init__(self, settings: SimServerSettings) -> None:
        self._settings = settings
        self._app: Flask | None = None
        super().__init__()

    def load_config(self) -> None:
        for key, value in gunicorn_options(self._settings).items():
            self.cfg.set(key, value)

    def load(self) -> Flask:
        if self._app is None:
            self._app = create_app(self._settings)
        return self._app


def serve(settings: SimServerSettings) -> None:
    """Run until SIGINT/SIGTERM."""
    SimGunicorn(settings).run()
