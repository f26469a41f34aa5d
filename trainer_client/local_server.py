"""Start a sim server on this machine, on a free loopback port, for as long as needed.

Used by ``chaser demo``, the benchmarks and the integration tests: all of them
want a real server process (granian) rather than an in-process test client.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

from trainer_client.sim_client import RetryPolicy, SimClient, SimUnavailable

START_TIMEOUT_S = 60.0


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class LocalService:
    """A ``chaser ... serve`` process on a free loopback port, up until ``stop``.

    Subclasses name the command and how to ask for health; ``start`` waits for the
    first healthy answer, ``kill`` dies at once (SIGKILL, as a crashed or unplugged
    host would), ``stop`` shuts down gracefully (SIGTERM, SIGKILL after 15 s).
    """

    name = "service"

    def __init__(
        self,
        extra_args: list[str] | None = None,
        log_path: Path | None = None,
        port: int | None = None,
        env: Mapping[str, str] | None = None,
    ) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.extra_args = extra_args or []
        self.log_path = log_path
        self.env = dict(env or {})
        """Variables added to this process's environment (``CHASER_TOKEN``, ...)."""
        self.process: subprocess.Popen[bytes] | None = None

    def command(self) -> list[str]:
        raise NotImplementedError

    def healthy(self) -> bool:
        """One health request: True when it answered, False when nothing did (yet)."""
        raise NotImplementedError

    def start(self) -> str:
        log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL  # noqa: SIM115
        # Its own process group, so ``kill`` takes the server's worker down with its main process.
        self.process = subprocess.Popen(
            [*self.command(), *self.extra_args],
            stdout=log,
            stderr=log,
            start_new_session=True,
            env={**os.environ, **self.env},
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.process.returncode}")
            if self.healthy():
                return self.url
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"{self.name} on port {self.port} did not answer in {START_TIMEOUT_S} s")

    def kill(self) -> None:
        """Die at once (SIGKILL), as a crashed or unplugged host would."""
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


class LocalSimServer(LocalService):
    """``with LocalSimServer() as url:`` runs ``chaser sim serve`` until the block ends."""

    name = "sim server"

    def command(self) -> list[str]:
        return [sys.executable, "-m", "chaser", "sim", "serve", "--port", str(self.port)]

    def healthy(self) -> bool:
        with SimClient(self.url, timeout_s=2.0, retry=RetryPolicy(attempts=1)) as client:
            try:
                client.health()
            except SimUnavailable:
                return False
            return True
