"""Start a detector service on this machine, on a free loopback port, for as long as needed.

For the integration tests and ``bench/detector.py``, which want the real thing (a
server process answering over TCP), not an in-process test client.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path

from detector_service.client import DetectorClient, DetectorUnavailable
from trainer_client.local_server import LocalService
from trainer_client.sim_client import RetryPolicy


class LocalDetectorServer(LocalService):
    """``with LocalDetectorServer(weights) as url:`` runs ``chaser detector serve`` meanwhile."""

    name = "detector service"

    def __init__(
        self,
        weights: Path,
        extra_args: list[str] | None = None,
        log_path: Path | None = None,
        port: int | None = None,
        env: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(extra_args, log_path, port, env)
        self.weights = weights

    def command(self) -> list[str]:
        cmd = [sys.executable, "-m", "chaser", "detector", "serve", "--port", str(self.port)]
        return [*cmd, "--weights", str(self.weights)]

    def healthy(self) -> bool:
        with DetectorClient(self.url, timeout_s=2.0, retry=RetryPolicy(attempts=1)) as client:
            try:
                client.health()
            except DetectorUnavailable:
                return False
            return True
