"""``python -m chaser.healthcheck sim|detector``: exit 0 when the local service answers.

The containers' ``HEALTHCHECK`` (and anything else that probes from inside the
container): the port and bind address come from the same settings the service
reads (``CHASER_SIM_PORT``, ``CHASER_DETECTOR_PORT``, ...), so a container moved to
another port by its environment is still probed where it listens. ``/healthz``
needs no token, so the probe never holds the secret. It sends through the clients'
own ``shared_schemas.http1`` connection, so a probe every few seconds costs a few
milliseconds of CPU.
"""

from __future__ import annotations

import argparse
import json
import sys

from pydantic import ValidationError

from shared_schemas.http1 import Http1Connection

ANY_ADDRESS = ("0.0.0.0", "::", "")


def target(service: str) -> tuple[str, int]:
    """Where the service of this container listens, from its own settings."""
    if service == "sim":
        from sim_server.settings import SimServerSettings

        sim = SimServerSettings.from_env()
        host, port = sim.host, sim.port
    else:
        from detector_service.settings import DetectorServerSettings

        det = DetectorServerSettings.from_env()
        host, port = det.host, det.port
    return ("127.0.0.1" if host in ANY_ADDRESS else host), port


def probe(host: str, port: int, timeout_s: float) -> str | None:
    """``None`` when ``GET /healthz`` answers 200 with status ok, else what went wrong."""
    conn = Http1Connection(host, port, timeout_s)
    try:
        response = conn.request("GET", "/healthz")
        body = response.body
    except OSError as exc:
        return f"{host}:{port}: {type(exc).__name__}: {exc}"
    finally:
        conn.close()
    if response.status != 200:
        return f"{host}:{port}: HTTP {response.status}"
    try:
        status = json.loads(body).get("status")
    except ValueError:
        status = None
    return None if status == "ok" else f"{host}:{port}: unexpected answer {body[:80]!r}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m chaser.healthcheck", description=__doc__)
    parser.add_argument("service", choices=["sim", "detector"])
    parser.add_argument("--timeout", type=float, default=3.0, help="seconds")
    args = parser.parse_args(argv)
    try:
        host, port = target(args.service)
    except ValidationError as exc:
        print(f"unhealthy: bad settings: {exc}", file=sys.stderr)
        return 1
    problem = probe(host, port, args.timeout)
    if problem:
        print(f"unhealthy: {problem}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
