"""Sim and trainer on separate hosts: training goes on when a sim host dies, and it rejoins.

Two sim servers, a detector and the trainer each on their own host: network
namespaces joined by a bridge (``tests/hosts.py``), as root where ``ip netns`` works,
else the loopback variant, which always runs too (one machine, several ports).
Every service holds the shared token; the sims' envs run in ``detector`` mode, so
every step also crosses from a sim host to the detector host with it.

The story, every wait bounded: the trainer (``chaser train`` in its own process,
finding both sims by resolving one name on its host) trains for a while; one sim
host's server is killed (SIGKILL, as a crash); the trainer records it down, moves
its envs to the other host and keeps training; the killed server is started again
(the trainer is paused with SIGSTOP meanwhile, so a slow restart cannot let the run
end first); the trainer finds it up, moves envs back at their episode ends, and
finishes its planned transitions. The trainer's own files (``events.jsonl``,
``train.csv``, ``summary.json``) tell what happened.
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hosts import Hosts, LoopbackHosts, NamespaceHosts, Process, namespaces_unavailable

from shared_schemas.auth import TOKEN_ENV
from trainer_client.local_server import free_port

TOKEN = "multi-host-token"
SIM_PORT = 8100
DETECTOR_PORT = 8200
# Room after the host returns: up to a probe interval of stepping before the trainer sees
# it, then an episode (25 steps an env) before a slot goes home. At the default 2 s
# interval, 500 steps ran out on a fast machine; at 0.2 s a returning host is seen within
# a few steps.
STEPS = 800
PROBE_INTERVAL_S = 0.2
ENVS = 4
WAIT_S = 90.0
NETNS_REASON = namespaces_unavailable()
PROBE = """
import http.client, sys
conn = http.client.HTTPConnection(sys.argv[1], int(sys.argv[2]), timeout=2)
try:
    conn.request("GET", "/healthz")
    sys.exit(0 if conn.getresponse().status == 200 else 1)
except OSError:
    sys.exit(1)
"""
"""Standard library only (``python -S``): a probe costs milliseconds, not an import of torch."""


def train_config(path: Path) -> Path:
    config = {
        "envs": ENVS,
        "steps": STEPS,
        "seed": 5,
        "threads": 1,
        "log_every": 20,
        "probe_interval_s": PROBE_INTERVAL_S,
        "checkpoint_every": 100_000,
        "tensorboard": False,
        "progress": False,
        "env": {
            "camera": {"width": 64, "height": 48},
            "observation_mode": "detector",
            "max_steps": 25,  # short episodes: envs go home soon after their server returns
            "lost_limit": 1000,
        },
        "ddpg": {
            "hidden": [32, 32],
            "batch_size": 16,
            "warmup_steps": 64,
            "buffer_size": 5000,
            "critic_warmup_updates": 10,
        },
    }
    path.write_text(json.dumps(config))
    return path


@dataclass
class Run:
    out: Path

    def events(self) -> list[dict[str, Any]]:
        path = self.out / "events.jsonl"
        if not path.exists():
            return []
        lines = path.read_text().splitlines()
        return [json.loads(line) for line in lines if line.strip().endswith("}")]

    def steps(self) -> int:
        path = self.out / "train.csv"
        if not path.exists():
            return 0
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("step")]
        return max((int(r["step"]) for r in rows), default=0)

    def event(self, kind: str, url: str, after: float = 0.0) -> dict[str, Any] | None:
        for e in self.events():
            if e["kind"] == kind and e["url"] == url and e["time"] >= after:
                return e
        return None


def wait_for(
    what: str, check: Callable[[], Any], trainer: Process, timeout_s: float = WAIT_S
) -> Any:
    """Poll ``check`` (every 20 ms, at most ``timeout_s``) until it is truthy."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        if trainer.popen.poll() is not None:
            rc = trainer.popen.returncode
            pytest.fail(f"the trainer ended (rc {rc}) before {what}:\n{trainer.log.read_text()}")
        time.sleep(0.02)
    pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")


class Cluster:
    """The four hosts' services, started and probed the same way on either kind of hosts."""

    def __init__(self, hosts: Hosts, loopback: bool) -> None:
        self.hosts = hosts
        self.loopback = loopback
        for role in ("detector", "sim1", "sim2", "trainer"):
            hosts.add(role)
        self.ports = {
            "detector": free_port() if loopback else DETECTOR_PORT,
            "sim1": free_port() if loopback else SIM_PORT,
            "sim2": free_port() if loopback else SIM_PORT,
        }

    def url(self, role: str) -> str:
        return f"http://{self.hosts.host(role).address}:{self.ports[role]}"

    def start_detector(self, weights: Path) -> Process:
        argv = [sys.executable, "-m", "chaser", "detector", "serve", "--weights", str(weights)]
        return self.hosts.start("detector", argv, self._env("detector"), "detector")

    def start_sim(self, role: str, name: str) -> Process:
        argv = [sys.executable, "-m", "chaser", "sim", "serve"]
        argv += ["--detector-url", self.url("detector")]
        return self.hosts.start(role, argv, self._env(role), name)

    def _env(self, role: str) -> dict[str, str]:
        address, port = self.hosts.host(role).address, str(self.ports[role])
        env = {TOKEN_ENV: TOKEN, "CHASER_SIM_MAX_ENVS": "16"}
        if role == "detector":
            env |= {"CHASER_DETECTOR_HOST": address, "CHASER_DETECTOR_PORT": port}
        else:
            env |= {"CHASER_SIM_HOST": address, "CHASER_SIM_PORT": port}
        return env

    def reachable(self, role: str) -> bool:
        """``GET /healthz`` from the trainer's host: across the network, not from inside."""
        host, port = self.hosts.host(role).address, str(self.ports[role])
        argv = [sys.executable, "-S", "-c", PROBE, host, port]
        return self.hosts.run("trainer", argv, {}, timeout_s=30) == 0

    def wait_reachable(self, processes: dict[str, Process]) -> None:
        """Until every one of ``processes`` answers (at most 60 s)."""
        waiting = dict(processes)
        deadline = time.monotonic() + 60
        while waiting and time.monotonic() < deadline:
            for role, process in list(waiting.items()):
                if process.popen.poll() is not None:
                    pytest.fail(f"{role} exited: {process.log.read_text()[-2000:]}")
                if self.reachable(role):
                    del waiting[role]
            time.sleep(0.1)
        if waiting:
            pytest.fail(f"not reachable from the trainer's host: {', '.join(waiting)}")

    def sim_spec(self) -> str:
        if self.loopback:
            return f"{self.url('sim1')},{self.url('sim2')}"
        # One name, both sim hosts: the trainer's host resolves it to both addresses.
        sims = [self.hosts.host("sim1").address, self.hosts.host("sim2").address]
        self.hosts.set_hosts_file("trainer", {"sim": sims})
        return f"dns+http://sim:{SIM_PORT}"


@pytest.fixture(params=["netns", "loopback"])
def cluster(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Cluster]:
    if request.param == "netns" and NETNS_REASON is not None:
        pytest.skip(f"network namespaces unavailable: {NETNS_REASON}")
    logs = tmp_path / "logs"
    logs.mkdir()
    hosts: Hosts = NamespaceHosts(logs) if request.param == "netns" else LoopbackHosts(logs)
    try:
        yield Cluster(hosts, loopback=request.param == "loopback")
    finally:
        hosts.close()


def test_training_survives_a_sim_host_dying_and_rejoins_it(
    cluster: Cluster, fresh_weights: Path, tmp_path: Path
) -> None:
    detector = cluster.start_detector(fresh_weights)
    sim1 = cluster.start_sim("sim1", "sim1")
    sim2 = cluster.start_sim("sim2", "sim2")
    cluster.wait_reachable({"detector": detector, "sim1": sim1, "sim2": sim2})

    out = tmp_path / "run"
    argv = [sys.executable, "-m", "chaser", "train", "--sim", cluster.sim_spec()]
    argv += ["--sims-min", "2", "--config", str(train_config(tmp_path / "train.json"))]
    argv += ["--out", str(out), "--no-progress"]
    trainer = cluster.hosts.start("trainer", argv, {TOKEN_ENV: TOKEN}, "trainer")
    run = Run(out)
    cut, other = cluster.url("sim1"), cluster.url("sim2")

    # Training across both hosts.
    wait_for("100 transitions", lambda: run.steps() >= 100, trainer)

    # Cut one sim host: its server dies at once.
    sim1.kill()
    down = wait_for("the trainer to see sim1 down", lambda: run.event("server_down", cut), trainer)
    at_down = max(run.steps(), int(down["step"]))
    wait_for("training to go on with sim2", lambda: run.steps() >= at_down + 60, trainer)
    moved = [e for e in run.events() if e["kind"] == "env_moved" and e["url"] == other]
    assert moved, "the dead host's envs were re-created on the other host"

    # The host comes back; the trainer is held meanwhile so the run cannot end first.
    trainer.signal(signal.SIGSTOP)
    try:
        back = cluster.start_sim("sim1", "sim1-restarted")
        cluster.wait_reachable({"sim1": back})
    finally:
        trainer.signal(signal.SIGCONT)
    up = wait_for("the trainer to see sim1 up", lambda: run.event("server_up", cut), trainer)
    wait_for(
        "an env to move back to sim1",
        lambda: run.event("env_moved", cut, after=float(up["time"])),
        trainer,
    )

    # The run finishes its plan, with everything it learned kept.
    try:
        code = trainer.popen.wait(timeout=WAIT_S)
    except subprocess.TimeoutExpired:
        pytest.fail("the trainer did not finish in time:\n" + trainer.log.read_text()[-3000:])
    assert code == 0, trainer.log.read_text()[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == STEPS
    kinds = [e.split()[0] for e in summary["sim_events"]]
    assert kinds.count("server_down") == 1 and kinds.count("server_up") == 1
    assert (out / "checkpoint.pt").exists() and (out / "policy.pt").exists()
    log = trainer.log.read_text()
    assert "training against 2 sim server(s)" in log
    if not cluster.loopback:
        assert cluster.url("sim1") in log and cluster.url("sim2") in log, "found by name"
