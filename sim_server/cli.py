"""``chaser sim ...``: serve the sim, print its OpenAPI document."""

from __future__ import annotations

import argparse
import json

from shared_schemas.openapi import SIM_ROUTES, build_openapi
from shared_schemas.version import PACKAGE_VERSION
from sim_server.settings import DEFAULT_PORT, SimServerSettings


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser("sim", help="the PyBullet sim server")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)

    serve = sim_sub.add_parser("serve", help="serve envs over HTTP (gunicorn, one process)")
    defaults = SimServerSettings()
    serve.add_argument("--host", default=defaults.host, help="bind address (default loopback)")
    serve.add_argument("--port", type=int, default=DEFAULT_PORT)
    serve.add_argument("--threads", type=int, default=defaults.threads)
    serve.add_argument("--max-envs", type=int, default=defaults.max_envs)
    serve.add_argument("--env-ttl", type=float, default=defaults.env_ttl_s, help="seconds")
    serve.add_argument("--reap-interval", type=float, default=defaults.reap_interval_s)
    serve.add_argument("--max-body", type=int, default=defaults.max_body_bytes, help="bytes")
    serve.set_defaults(func=_serve)

    openapi = sim_sub.add_parser("openapi", help="print the OpenAPI document")
    openapi.set_defaults(func=_openapi)


def _serve(args: argparse.Namespace) -> int:
    from sim_server.serve import serve

    serve(
        SimServerSettings(
            host=args.host,
            port=args.port,
            threads=args.threads,
            max_envs=args.max_envs,
            env_ttl_s=args.env_ttl,
            reap_interval_s=args.reap_interval,
            max_body_bytes=args.max_body,
        )
    )
    return 0


def _openapi(args: argparse.Namespace) -> int:
    print(json.dumps(build_openapi("chaser sim server", PACKAGE_VERSION, SIM_ROUTES), indent=2))
    return 0
