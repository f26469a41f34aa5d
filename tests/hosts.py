"""Hosts for the multi-host tests: network namespaces joined by a bridge, or loopback ports.

``NamespaceHosts`` makes one network namespace per host (``ip netns``), each with a
veth link to a bridge in a hub namespace, and addresses from 198.18.0.0/24 (the
benchmarking range, RFC 2544) assigned inside those namespaces only: the machine's
own interfaces and routes are never touched. Each host can also get its own
``/etc/hosts`` (``ip netns exec`` mounts ``/etc/netns/NAME/hosts`` over it), which is
how the trainer's host resolves one name to several sim hosts, as Docker's DNS or a
Kubernetes headless Service would. ``LoopbackHosts`` is the same interface on
127.0.0.1 with one port per service, for machines without root or ``ip``.

Every process is started in its own process group and killed with it; on exit
every namespace is deleted (after killing whatever still runs in it) and every
``/etc/netns`` entry removed. Stale namespaces of an earlier, killed test run (same
prefix, dead owner pid) are deleted first.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

PREFIX = "chaser-t"
SUBNET = "198.18.0"
NETNS_ETC = Path("/etc/netns")
COMMAND_TIMEOUT_S = 20


def namespaces_unavailable() -> str | None:
    """Why namespaces cannot be used here (a missing component), or ``None``."""
    if shutil.which("ip") is None:
        return "the 'ip' command (Debian package iproute2) is not installed"
    if os.geteuid() != 0:
        return f"network namespaces need root (this test runs as uid {os.geteuid()})"
    name = f"{PREFIX}probe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, check=False)
    if made.returncode != 0:
        return f"'ip netns add' failed: {made.stderr.decode(errors='replace').strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True, check=False)
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=COMMAND_TIMEOUT_S)


@dataclass
class Host:
    role: str
    address: str
    prefix: list[str] = field(default_factory=list)
    """Put before a command to run it on this host (``ip netns exec NS``)."""


@dataclass
class Process:
    host: Host
    popen: subprocess.Popen[bytes]
    log: Path

    def kill(self) -> None:
        """SIGKILL the whole process group: the host's service dies at once."""
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=10)

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, sig)


class Hosts:
    """Base: starts processes on hosts and keeps track of them for cleanup."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.hosts: dict[str, Host] = {}
        self.processes: list[Process] = []

    def host(self, role: str) -> Host:
        return self.hosts[role]

    def add(self, role: str) -> Host:
        raise NotImplementedError

    def set_hosts_file(self, role: str, entries: dict[str, list[str]]) -> None:
        raise NotImplementedError

    def start(self, role: str, argv: list[str], env: Mapping[str, str], name: str) -> Process:
        host = self.hosts[role]
        log = self.logs / f"{name}.log"
        out = open(log, "ab")  # noqa: SIM115
        popen = subprocess.Popen(
            [*host.prefix, *argv],
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, **env},
            start_new_session=True,
        )
        out.close()
        process = Process(host, popen, log)
        self.processes.append(process)
        return process

    def run(self, role: str, argv: list[str], env: Mapping[str, str], timeout_s: float) -> int:
        """A short command on a host; its exit status."""
        host = self.hosts[role]
        done = subprocess.run(
            [*host.prefix, *argv],
            env={**os.environ, **env},
            capture_output=True,
            timeout=timeout_s,
            check=False,
        )
        return done.returncode

    def close(self) -> None:
        for process in reversed(self.processes):
            process.kill()

    def __enter__(self) -> Hosts:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LoopbackHosts(Hosts):
    """Every "host" is 127.0.0.1: services differ by port only."""

    def add(self, role: str) -> Host:
        self.hosts[role] = Host(role, "127.0.0.1")
        return self.hosts[role]

    def set_hosts_file(self, role: str, entries: dict[str, list[str]]) -> None:
        raise NotImplementedError("loopback hosts share this machine's /etc/hosts")


class NamespaceHosts(Hosts):
    """One network namespace per host on a shared bridge (198.18.0.0/24)."""

    def __init__(self, logs: Path) -> None:
        super().__init__(logs)
        self.tag = f"{PREFIX}{os.getpid()}"
        self.hub = f"{self.tag}-hub"
        self.namespaces: list[str] = []
        self.links: dict[str, str] = {}
        """role → its veth end on the bridge (in the hub namespace)."""
        self._etc: list[Path] = []
        remove_stale()
        self._add_namespace(self.hub)
        _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.hub, "link", "set", "br0", "up")

    def _add_namespace(self, name: str) -> None:
        _ip("netns", "add", name)
        self.namespaces.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def add(self, role: str) -> Host:
        index = len(self.hosts) + 1
        ns = f"{self.tag}-{role}"
        self._add_namespace(ns)
        address = f"{SUBNET}.{10 + index}"
        # veth names: 15 characters at most, unique on this machine.
        here, there = f"vh{os.getpid() % 100000}x{index}", f"vb{os.getpid() % 100000}x{index}"
        _ip(
            "link",
            "add",
            here,
            "netns",
            ns,
            "type",
            "veth",
            "peer",
            "name",
            there,
            "netns",
            self.hub,
        )
        _ip("-n", self.hub, "link", "set", there, "master", "br0")
        _ip("-n", self.hub, "link", "set", there, "up")
        _ip("-n", ns, "addr", "add", f"{address}/24", "dev", here)
        _ip("-n", ns, "link", "set", here, "up")
        self.links[role] = there
        host = Host(role, address, ["ip", "netns", "exec", ns])
        self.hosts[role] = host
        return host

    def set_hosts_file(self, role: str, entries: dict[str, list[str]]) -> None:
        """The host's own /etc/hosts: ``name`` → every address listed (and localhost)."""
        ns = f"{self.tag}-{role}"
        folder = NETNS_ETC / ns
        folder.mkdir(parents=True, exist_ok=True)
        self._etc.append(folder)
        lines = ["127.0.0.1 localhost"]
        lines += [f"{a} {name}" for name, addresses in entries.items() for a in addresses]
        (folder / "hosts").write_text("\n".join(lines) + "\n")

    def close(self) -> None:
        try:
            super().close()
        finally:
            for ns in reversed(self.namespaces):
                delete_namespace(ns)
            for folder in self._etc:
                shutil.rmtree(folder, ignore_errors=True)


def delete_namespace(ns: str) -> None:
    """Kill what still runs in ``ns``, then delete it (its veths go with it)."""
    pids = subprocess.run(
        ["ip", "netns", "pids", ns], capture_output=True, text=True, check=False
    ).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)
    for _ in range(50):  # up to ~5 s for the killed processes to leave
        if not subprocess.run(
            ["ip", "netns", "pids", ns], capture_output=True, text=True, check=False
        ).stdout.split():
            break
        time.sleep(0.1)
    subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)


def remove_stale() -> None:
    """Namespaces a killed earlier run left behind (its pid is gone)."""
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False)
    for line in listed.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        if not name.startswith(PREFIX) or "probe" in name:
            continue
        owner = name[len(PREFIX) :].split("-")[0]
        if owner.isdigit() and not Path(f"/proc/{owner}").exists():
            delete_namespace(name)
            shutil.rmtree(NETNS_ETC / name, ignore_errors=True)
