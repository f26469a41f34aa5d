"""Start a detector service on this machine, on a free loopback port, for as long as needed.

For the integration tests and ``bench/detector.py``, which want the real thing (a
gunicorn process answering over TCP), not an in-process test client.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from detector_service.client import DetectorClient, DetectorUnavailable
from trainer_client.local_server import free_port
from trainer_client.sim_client import RetryPolicy

START_TIMEOUT_S = 60.0


class LocalDetectorServer:
    """``with LocalDetectorServer(weights) as url:`` runs ``chaser detector serve`` meanwhile."""

    def __init__(
        self,
        weights: Path,
        extra_args: list[str] | None = None,
        log_path: Path | None = None,
        port: int | None = None,
    ) -> None:
        self.weights = weights
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.extra_args = extra_args or []
        self.log_path = log_path
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> str:
        cmd = [sys.executable, "-m", "chaser", "detector", "serve", "--port", str(self.port)]
        cmd += ["--weights", str(self.weights), *self.extra_args]
        log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL  # noqa: SIM115
        # Its own process group, so ``kill`` takes the gunicorn workers down with the master.
        self.process = subprocess.Popen(cmd, stdout=log, stderr=log, start_new_session=True)
        deadline = time.monotonic() + START_TIMEOUT_S
        with DetectorClient(self.url, timeout_s=2.0, retry=RetryPolicy(attempts=1)) as client:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    raise RuntimeError(f"detector service exited with {self.process.returncode}")
                try:
                    client.health()
                    return self.url
                except DetectorUnavailable:
                    time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"detector service on port {self.port} did not answer in time")

    def kill(self) -> None:
        """Die at once (SIGKILL), as a crashed host would."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=5)

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=5)

    def __enter__(self) -> str:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
