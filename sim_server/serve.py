"""Serving the sim app: one worker process, many threads (``shared_schemas.serving``).

Envs live in the process's memory, so a sim server is exactly one worker
process; its threads (``threads``, default 8: more than the envs a trainer steps in
one batch needs, so health probes, renders and the live view never queue behind a
batch) let many clients share it. PyBullet holds the GIL while it steps, so one
server uses about one core: scale out with more servers (one per core, on this or
other hosts), not more processes per server.

On SIGTERM (``docker stop``, a Kubernetes rollout) the server stops accepting, lets
the requests in flight finish for up to ``graceful_timeout_s`` and then exits; a
trainer's next step finds the server gone and moves its envs elsewhere.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from flask import Flask
from granian.server import MPServer

from shared_schemas.serving import granian_server, run
from sim_server.app import create_app
from sim_server.settings import SimServerSettings


def server(settings: SimServerSettings) -> tuple[MPServer, Callable[[], Flask]]:
    """The HTTP server of ``settings`` and the loader that builds the app in its worker."""
    return granian_server(
        partial(create_app, settings),
        settings.host,
        settings.port,
        workers=1,
        threads=settings.threads,
        graceful_timeout_s=settings.graceful_timeout_s,
    )


def serve(settings: SimServerSettings) -> None:
    """Run until SIGINT/SIGTERM."""
    run(*server(settings))
