"""``chaser sim ...``: serve the sim, print its OpenAPI document."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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
    serve.add_argument("--mavlink-speedup", type=float, default=1.0, help="sim s per wall s")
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
    from sim_server.serve import serve

    fields: dict[str, object] = {
        "host": args.host,
        "port": args.port,
        "threads": args.threads,
        "max_envs": args.max_envs,
        "env_ttl_s": args.env_ttl,
        "reap_interval_s": args.reap_interval,
        "max_body_bytes": args.max_body,
        "mavlink": args.mavlink,
        "mavlink_speedup": args.mavlink_speedup,
        "mavlink_seed": args.mavlink_seed,
    }
    if args.mavlink_env:
        from sim_server.mavlink_vehicle import vehicle_env_config

        overrides = json.loads(Path(args.mavlink_env).read_text())
        fields["mavlink_env"] = vehicle_env_config(**overrides)
    if args.mavlink_host:
        fields["mavlink_hosts"] = args.mavlink_host
    serve(SimServerSettings.model_validate(fields))
    return 0


def _openapi(args: argparse.Namespace) -> int:
    print(json.dumps(build_openapi("chaser sim server", PACKAGE_VERSION, SIM_ROUTES), indent=2))
    return 0
