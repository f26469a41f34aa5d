"""``chaser sim ...``: serve the sim, print its OpenAPI document."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from shared_schemas.openapi import SIM_ROUTES, build_openapi
from shared_schemas.version import PACKAGE_VERSION
from sim_server.settings import DEFAULT_PORT, SimServerSettings


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser("sim", help="the PyBullet sim server")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)

    serve = sim_sub.add_parser(
        "serve",
        help="serve envs over HTTP (granian, one process)",
        description="Flags beat the environment (CHASER_SIM_HOST, CHASER_SIM_PORT, "
        "CHASER_SIM_THREADS, ..., CHASER_TOKEN, CHASER_DETECTOR_URL), which beats the defaults.",
    )
    defaults = SimServerSettings()
    serve.add_argument("--host", help=f"bind address (default {defaults.host}: loopback only)")
    serve.add_argument("--port", type=int, help=f"default {DEFAULT_PORT}")
    serve.add_argument("--threads", type=int, help=f"app threads (default {defaults.threads})")
    serve.add_argument("--max-envs", type=int, help=f"default {defaults.max_envs}")
    serve.add_argument("--env-ttl", type=float, help=f"seconds (default {defaults.env_ttl_s:g})")
    serve.add_argument("--reap-interval", type=float, help="seconds")
    serve.add_argument("--max-body", type=int, help=f"bytes (default {defaults.max_body_bytes})")
    serve.add_argument(
        "--detector-url",
        help="detector service for envs in 'detector' mode that name none (CHASER_DETECTOR_URL)",
    )
    serve.add_argument(
        "--graceful-timeout",
        type=int,
        help=f"seconds in-flight requests get on SIGTERM (default {defaults.graceful_timeout_s})",
    )
    serve.add_argument(
        "--access-log",
        action="store_true",
        default=None,
        help="log every request with its X-Request-ID (CHASER_SIM_ACCESS_LOG)",
    )
    serve.add_argument(
        "--step-routes",
        choices=["wsgi", "flask"],
        help="who answers the step routes (default wsgi: the plain WSGI fast path)",
    )
    serve.add_argument(
        "--mavlink",
        action="append",
        default=[],
        metavar="URL",
        help="also fly a new env's chaser as a MAVLink vehicle (ArduCopter in GUIDED) on "
        "this link, e.g. udpout:127.0.0.1:14550 or tcpin:127.0.0.1:5760; repeatable",
    )
    serve.add_argument(
        "--mavlink-env", metavar="FILE", help="EnvConfig JSON for those envs (fields override)"
    )
    serve.add_argument("--mavlink-speedup", type=float, help="sim s per wall s (default 1)")
    serve.add_argument("--mavlink-seed", type=int, help="seed of the vehicles' first episode")
    serve.add_argument(
        "--mavlink-host",
        action="append",
        metavar="HOST",
        help="a host REST clients may attach vehicle links to (default: loopback only)",
    )
    serve.set_defaults(func=_serve)

    openapi = sim_sub.add_parser("openapi", help="print the OpenAPI document")
    openapi.set_defaults(func=_openapi)


def _serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from sim_server.serve import serve

    flags: dict[str, object] = {
        "host": args.host,
        "port": args.port,
        "threads": args.threads,
        "max_envs": args.max_envs,
        "env_ttl_s": args.env_ttl,
        "reap_interval_s": args.reap_interval,
        "max_body_bytes": args.max_body,
        "detector_url": args.detector_url,
        "graceful_timeout_s": args.graceful_timeout,
        "access_log": args.access_log,
        "step_routes": args.step_routes,
        "mavlink": args.mavlink or None,
        "mavlink_speedup": args.mavlink_speedup,
        "mavlink_seed": args.mavlink_seed,
        "mavlink_hosts": args.mavlink_host,
    }
    fields = {k: v for k, v in flags.items() if v is not None}
    if args.mavlink_env:
        from sim_server.mavlink_vehicle import vehicle_env_config

        overrides = json.loads(Path(args.mavlink_env).read_text())
        fields["mavlink_env"] = vehicle_env_config(**overrides)
    try:
        settings = SimServerSettings.from_env(fields)
    except ValidationError as exc:
        print(f"chaser sim serve: {exc}", file=sys.stderr)
        return 2
    serve(settings)
    return 0


def _openapi(args: argparse.Namespace) -> int:
    print(json.dumps(build_openapi("chaser sim server", PACKAGE_VERSION, SIM_ROUTES), indent=2))
    return 0
