"""The load bench's 10-second variant: 8 sim clients, then 4 detector clients, 0 errors.

The same pool as ``bench/load.py`` (``trainer_client.loadgen``: one process per client,
its own env and connection, a common start and deadline) against real loopback
servers, for 6 s and 4 s (10 s of load in all). What is asserted is correctness under
concurrency: no client saw an error, every client was served, and the servers still
answer; the latencies and throughput are the bench's to report, not the test's to judge.
"""

from __future__ import annotations

from pathlib import Path

from detector_service.client import DetectorClient
from detector_service.local_server import LocalDetectorServer
from trainer_client.loadgen import LoadConfig, run_load
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient


def test_eight_sim_clients_for_six_seconds_see_no_error(tmp_path: Path) -> None:
    with LocalSimServer(log_path=tmp_path / "sim.log") as url:
        result = run_load(LoadConfig(target="sim", url=url, clients=8, seconds=6.0))
        assert result.errors == 0, result.error_samples
        assert len(result.requests_per_client) == 8
        assert min(result.requests_per_client) > 0, result.requests_per_client
        with SimClient(url) as client:
            assert client.list_envs().envs == []  # every client removed its env
            assert client.health().status == "ok"


def test_four_detector_clients_for_four_seconds_see_no_error(
    fresh_weights: Path, tmp_path: Path
) -> None:
    with LocalDetectorServer(fresh_weights, log_path=tmp_path / "detector.log") as url:
        result = run_load(LoadConfig(target="detector", url=url, clients=4, seconds=4.0))
        assert result.errors == 0, result.error_samples
        assert min(result.requests_per_client) > 0, result.requests_per_client
        with DetectorClient(url) as client:
            assert client.health().status == "ok"
