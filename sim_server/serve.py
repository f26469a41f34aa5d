"""Serving the sim app with gunicorn: one process, many threads.

Envs live in the process's memory, so a sim server is exactly one worker
process; its threads (``threads``, default 8: more than the envs a trainer steps in
one batch needs, so health probes, renders and the live view never queue behind a
batch) let many clients share it. PyBullet holds the GIL while it steps, so one
server uses about one core: scale out with more servers (one per core, on this or
other hosts), not more processes per server.

On SIGTERM (``docker stop``, a Kubernetes rollout) gunicorn stops accepting, lets
the requests in flight finish for up to ``graceful_timeout_s`` and then exits; a
trainer's next step finds the server gone and moves its envs elsewhere.
"""

from __future__ import annotations

from typing import Any

from flask import Flask
from gunicorn.app.base import BaseApplication

from shared_schemas.request_ids import ACCESS_LOG_FORMAT, configure_logging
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
        "graceful_timeout": settings.graceful_timeout_s,  # SIGTERM lets in-flight steps finish
        "accesslog": "-" if settings.access_log else None,
        "access_log_format": ACCESS_LOG_FORMAT,
        "loglevel": "info",
        # gunicorn's control socket is one path per user: a detector beside us would clash.
        "control_socket_disable": True,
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
            configure_logging()
            self._app = create_app(self._settings)
        return self._app


def serve(settings: SimServerSettings) -> None:
    """Run until SIGINT/SIGTERM."""
    SimGunicorn(settings).run()
