"""Serving the detector: worker processes x threads, torch threads per worker.

The detector is stateless, so any number of worker processes can serve it; each
loads its own copy of the (small) model inside the worker and sets its own torch
intra-op thread count (``torch_threads``, default 1) before the first frame.
Defaults: **1 worker, 4 threads, 1 torch thread**. Torch releases the GIL inside
its kernels, so one worker's threads already run several inferences at once (one
core each), share one model and one ``/metrics`` view, and leave the other
cores to the sim workers that render the frames. One torch thread per inference
is also the fastest per core for frames this small: intra-op parallelism on a
160x120 frame costs more in synchronisation than it gains. Add ``--workers`` to
isolate crashes or to spread Python-side decoding over more cores. The server is
the sim's (``shared_schemas.serving``).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from flask import Flask
from granian.server import MPServer

from detector_service.cpu import resolve_precision
from detector_service.model import load_weights
from detector_service.onnx_graphs import resolve_runtime
from detector_service.settings import DetectorServerSettings
from shared_schemas.serving import granian_server, run


def server(settings: DetectorServerSettings) -> tuple[MPServer, Callable[[], Flask]]:
    """The HTTP server of ``settings`` and the loader that builds the app in each worker."""
    from detector_service.app import create_app

    return granian_server(
        partial(create_app, settings),
        settings.host,
        settings.port,
        workers=settings.workers,
        threads=settings.threads,
        graceful_timeout_s=settings.graceful_timeout_s,
    )


def serve(settings: DetectorServerSettings) -> None:
    """Check the weights load and the runtime can run them, then run until
    SIGINT/SIGTERM.

    The checks run here, before any worker starts, so a missing or foreign weights
    file is one clear ``WeightsError``, and ``--runtime onnxruntime`` where it cannot
    run one clear ``RuntimeUnavailable``, rather than every worker failing to boot.
    """
    load_weights(settings.weights)
    resolve_runtime(settings.runtime, resolve_precision(settings.precision), compiled=True)
    run(*server(settings))
