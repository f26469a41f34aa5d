"""Finding the sim servers: URLs as given, or every address a DNS name resolves to.

``dns+http://sim:8100`` stands for one sim server per address that ``sim`` resolves
to, each as ``http://ADDRESS:8100``. That is how a trainer finds every replica of
``docker compose up --scale sim=4`` (Docker's DNS answers a service name with all
its containers) and every ready pod behind a Kubernetes headless Service, without
knowing how many there are. Plain ``http://`` URLs are kept as they are.

Resolution happens once, when the trainer starts (and again on ``--resume``):
replicas added later join at the trainer's next start. ``min_count`` and ``wait_s``
let a trainer started beside its sims wait until enough of them are in DNS (a
headless Service lists a pod only once it is ready).
"""

from __future__ import annotations

import ipaddress
import socket
import time
import urllib.parse
from collections.abc import Callable
from typing import Any

DNS_PREFIX = "dns+"
Resolver = Callable[..., list[tuple[Any, ...]]]


class DiscoveryError(Exception):
    """A sim spec could not be resolved, or fewer sims were found than required."""


def is_dns_spec(spec: str) -> bool:
    return spec.startswith(DNS_PREFIX)


def expand(spec: str, resolve: Resolver = socket.getaddrinfo) -> list[str]:
    """The sim URLs one spec stands for (in address order, no duplicates)."""
    if not is_dns_spec(spec):
        return [spec.rstrip("/")]
    url = urllib.parse.urlsplit(spec[len(DNS_PREFIX) :])
    if url.scheme not in ("http", "https") or not url.hostname:
        raise DiscoveryError(f"expected dns+http://NAME:PORT, got {spec!r}")
    port = url.port or (443 if url.scheme == "https" else 80)
    try:
        answers = resolve(url.hostname, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise DiscoveryError(f"{url.hostname!r} does not resolve: {exc}") from exc
    addresses = sorted({str(a[4][0]) for a in answers}, key=_address_key)
    path = url.path.rstrip("/")
    return [f"{url.scheme}://{_host(a)}:{port}{path}" for a in addresses]


def discover(
    specs: list[str],
    min_count: int = 1,
    wait_s: float = 0.0,
    interval_s: float = 1.0,
    resolve: Resolver = socket.getaddrinfo,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> list[str]:
    """Every URL the specs stand for; waits up to ``wait_s`` for ``min_count`` of them."""
    deadline = clock() + wait_s
    while True:
        urls: list[str] = []
        problem = ""
        for spec in specs:
            try:
                urls += [u for u in expand(spec, resolve) if u not in urls]
            except DiscoveryError as exc:
                problem = str(exc)
        if len(urls) >= min_count:
            return urls
        if clock() >= deadline:
            found = f"found {len(urls)} ({', '.join(urls) or 'none'})"
            raise DiscoveryError(
                f"needed at least {min_count} sim servers from {', '.join(specs)}: {found}"
                + (f"; {problem}" if problem else "")
            )
        sleep(max(0.0, min(interval_s, deadline - clock())))


def _address_key(address: str) -> tuple[int, int]:
    ip = ipaddress.ip_address(address.partition("%")[0])
    return ip.version, int(ip)


def _host(address: str) -> str:
    return f"[{address}]" if ":" in address else address
