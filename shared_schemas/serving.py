"""Running a service's Flask app under granian: worker processes x threads, graceful stop.

Why granian and not gunicorn: a training step is one small request, so the server's
own cost per request is the hot path's floor. Measured side by side on the 2-core
development machine (``bench/servers.py``, the same app, 8 threads, one kept-alive
client), granian answers ``GET /healthz`` in 0.43x and one env step in 0.73x of
gunicorn gthread's time: its HTTP side is Rust (hyper) and hands the request to a
Python thread once, where gthread passes every request between its polling thread
and a pool thread and writes the headers and the body in two system calls.

Each worker process builds its own app from ``factory`` after it starts, so the
threads an app starts (the sim's env reaper, MAVLink vehicles) live in the process
that serves it. On SIGTERM or SIGINT granian stops accepting, lets the requests in
flight finish for up to ``graceful_timeout_s``, then kills what is left and exits.
The access log is the app's own (``request_ids.install_request_context``), so its lines
carry the request id the app assigned.
"""

from __future__ import annotations

import gc
from collections.abc import Callable
from functools import partial

from flask import Flask
from granian.constants import HTTPModes, Interfaces
from granian.log import LogLevels
from granian.server import MPServer

from shared_schemas.request_ids import configure_logging


def _build(factory: Callable[[], Flask]) -> Flask:
    configure_logging()
    app = factory()
    gc.collect()
    gc.freeze()
    return app


def granian_server(
    factory: Callable[[], Flask],
    host: str,
    port: int,
    workers: int,
    threads: int,
    graceful_timeout_s: int,
) -> tuple[MPServer, Callable[[], Flask]]:
    """The server and the loader its workers call (``factory`` must pickle: spawn-safe)."""
    server = MPServer(
        "chaser",  # only a label: the app comes from the loader below
        address=host,
        port=port,
        interface=Interfaces.WSGI,
        workers=workers,
        blocking_threads=threads,
        http=HTTPModes.http1,
        websockets=False,
        log_level=LogLevels.info,
        log_access=False,
        workers_kill_timeout=graceful_timeout_s,
    )
    return server, partial(_build, factory)


def run(server: MPServer, loader: Callable[[], Flask]) -> None:
    """Serve until SIGINT/SIGTERM."""
    server.serve(target_loader=loader, wrap_loader=False)
