"""``chaser demo``, ``chaser train`` and ``chaser eval``."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import get_args

from shared_schemas.config import Scenery, TrackHysteresis


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    demo = subparsers.add_parser(
        "demo", help="the main job: evaluate the shipped policy and the PID, write the report"
    )
    demo.add_argument("--sim", help="use these sim servers instead of starting them")
    demo.add_argument("--servers", type=int, default=2, help="local sim servers to start")
    demo.add_argument("--scenario", default="all", help="as for chaser eval (default all)")
    demo.add_argument("--episodes", type=int, default=3, help="episodes per named scenario")
    demo.add_argument("--train", action="store_true", help="first train a fresh policy")
    demo.add_argument("--train-steps", type=int, default=30_000)
    demo.add_argument("--out", default="runs/demo")
    demo.set_defaults(func=_demo)

    train = subparsers.add_parser("train", help="train a DDPG policy against sim servers")
    train.add_argument(
        "--sim",
        help="comma-separated sim server URLs, or dns+http://NAME:PORT for every address "
        "of NAME (compose replicas, a Kubernetes headless Service); default: CHASER_SIMS, "
        "else start one on loopback for the run",
    )
    train.add_argument(
        "--sims-min", type=int, help="wait for at least this many sims (CHASER_SIMS_MIN)"
    )
    train.add_argument(
        "--sims-wait", type=float, help="seconds to wait for them (CHASER_SIMS_WAIT_S)"
    )
    train.add_argument("--envs", type=int, help="envs in total (default 4)")
    train.add_argument("--steps", type=int, help="env transitions (default 200000)")
    train.add_argument("--out", help="run directory (default runs/train)")
    train.add_argument("--seed", type=int)
    train.add_argument("--device", help="torch device: cpu (default) or cuda")
    train.add_argument("--threads", type=int, help="torch CPU threads (default 1)")
    train.add_argument("--config", help="a JSON TrainConfig; the flags above override its fields")
    train.add_argument("--resume", action="store_true", help="continue the run in --out")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.add_argument(
        "--oracle-noise",
        choices=["none", "detector"],
        help="detector: train on the oracle with the shipped detector's measured errors",
    )
    train.set_defaults(func=_train)

    ev = subparsers.add_parser("eval", help="evaluate a policy (and the PID) on the scenarios")
    ev.add_argument("--policy", default="shipped", help="policy.pt, a run dir, shipped, or pid")
    ev.add_argument("--compare", help="a second controller to fly the same episodes (pid)")
    ev.add_argument(
        "--sim", help="comma-separated sim server URLs or dns+http://NAME:PORT; default: start one"
    )
    ev.add_argument("--obs", default="oracle", choices=["oracle", "detector"])
    ev.add_argument(
        "--scenery",
        default="plain",
        choices=get_args(Scenery),
        help="textured: procedural ground and façades, for --obs detector (frames only)",
    )
    ev.add_argument(
        "--detector",
        help="detector service URL, as the sim servers reach it, for --obs detector; "
        "default: start one on loopback with the shipped weights",
    )
    add_track_arguments(ev)
    ev.add_argument(
        "--scenario",
        default="all",
        help="NAME, all, mixed, endurance or custom:FILE.json; comma-separated for several",
    )
    ev.add_argument("--episodes", type=int, default=5, help="episodes per named scenario")
    ev.add_argument("--out", default="runs/eval")
    ev.add_argument("--seed", type=int, help="evaluation seed base (default: EVAL_SEED)")
    ev.add_argument("--train-run", help="training run dir for the training-curve figure")
    ev.add_argument("--no-frames", action="store_true", help="skip the FOV snapshots")
    ev.add_argument("--json", action="store_true", help="print per-scenario metrics as JSON")
    ev.set_defaults(func=_eval)

    fly = subparsers.add_parser(
        "fly", help="fly a policy on an ArduPilot vehicle (or the sim's) over MAVLink"
    )
    fly.add_argument(
        "--mavlink",
        required=True,
        help="the vehicle's link: udpin:127.0.0.1:14550 (sim --mavlink udpout, SITL's "
        "default out), tcp:127.0.0.1:5760 (SITL, sim --mavlink tcpin), /dev/ttyACM0 ...",
    )
    fly.add_argument("--policy", default="shipped", help="policy.pt, a run dir, shipped, or pid")
    fly.add_argument("--sim", help="sim server URL: the oracle box (or frames) of its vehicle")
    fly.add_argument("--env", help="env id of the sim's vehicle (default: its only one)")
    fly.add_argument("--camera", help="camera device for --detector (0, /dev/video2, rtsp://...)")
    fly.add_argument("--detector", help="detector service URL: boxes from frames")
    add_track_arguments(fly)
    fly.add_argument("--altitude", type=float, default=15.0, help="takeoff height, m")
    fly.add_argument("--rate", type=float, default=10.0, help="setpoints per second (10-20)")
    fly.add_argument("--duration", type=float, help="seconds of chase (default: until Ctrl-C)")
    fly.add_argument("--land-wait", type=float, default=0.0, help="seconds to wait for disarm")
    fly.set_defaults(func=_fly)


def _demo(args: argparse.Namespace) -> int:
    from trainer_client.demo import main

    return main(args)


def split_list(spec: str) -> list[str]:
    """``a,b, c`` → ``["a", "b", "c"]``: the form of every list flag."""
    return [item.strip() for item in spec.split(",") if item.strip()]


@contextlib.contextmanager
def sim_urls(spec: str | None) -> Iterator[list[str]]:
    """The given URLs (``dns+http://NAME:PORT`` expanded), or one local sim server meanwhile."""
    if spec:
        from trainer_client.discovery import discover

        yield discover(split_list(spec))
        return
    from trainer_client.local_server import LocalSimServer

    print("no --sim given: starting a sim server on loopback", file=sys.stderr)
    with LocalSimServer() as url:
        yield [url]


def add_track_arguments(parser: argparse.ArgumentParser) -> None:
    """The detector's hysteresis in time (``TrackHysteresis``), for eval and fly."""
    parser.add_argument(
        "--track-fraction",
        type=float,
        help="detector boxes: a box next to the last one is taken down to this fraction "
        f"of the detector's threshold (default {TrackHysteresis().threshold_fraction})",
    )
    parser.add_argument(
        "--no-track", action="store_true", help="detector boxes: every frame on its own"
    )


def track_fields(args: argparse.Namespace) -> dict[str, bool | float]:
    """``--track-fraction`` / ``--no-track`` as ``TrackHysteresis`` fields."""
    fields: dict[str, bool | float] = {"enabled": not args.no_track}
    if args.track_fraction is not None:
        fields["threshold_fraction"] = args.track_fraction
    return fields


@contextlib.contextmanager
def detector_url(spec: str | None, obs: str) -> Iterator[str | None]:
    """The given URL, or (in detector mode) a local detector service for the block."""
    if spec or obs != "detector":
        yield spec
        return
    from detector_service.local_server import LocalDetectorServer
    from detector_service.settings import DEFAULT_WEIGHTS

    print("no --detector given: starting a detector service on loopback", file=sys.stderr)
    with LocalDetectorServer(DEFAULT_WEIGHTS) as url:
        yield url


def _train(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from trainer_client.checkpoint import CheckpointError
    from trainer_client.discovery import DiscoveryError, discover
    from trainer_client.settings import TrainerSettings
    from trainer_client.training import RunExists, TrainConfig, run

    try:
        env = TrainerSettings.from_env()
    except ValidationError as exc:
        print(f"chaser train: {exc}", file=sys.stderr)
        return 2
    config_file = args.config or env.config
    base = json.loads(Path(config_file).read_text()) if config_file else {}
    base.update({k: str(v) if isinstance(v, Path) else v for k, v in env.run_fields().items()})
    flags = {
        "envs": args.envs,
        "steps": args.steps,
        "out": args.out,
        "seed": args.seed,
        "device": args.device,
        "threads": args.threads,
    }
    base.update({k: v for k, v in flags.items() if v is not None})
    if args.no_progress:
        base["progress"] = False
    if args.oracle_noise == "detector":
        from detector_service.card import detector_noise

        base.setdefault("env", {})["oracle_noise"] = detector_noise().model_dump(mode="json")
    elif args.oracle_noise == "none":
        base.setdefault("env", {}).pop("oracle_noise", None)
    specs = split_list(args.sim) if args.sim else env.sims
    found: list[str] = []
    if specs:
        try:
            found = discover(
                specs,
                min_count=args.sims_min or env.sims_min,
                wait_s=args.sims_wait if args.sims_wait is not None else env.sims_wait_s,
            )
        except DiscoveryError as exc:
            print(f"chaser train: {exc}", file=sys.stderr)
            return 2
        print(f"training against {len(found)} sim server(s): {', '.join(found)}", file=sys.stderr)
    with sim_urls(",".join(found) or None) as urls:
        config = TrainConfig.model_validate({**base, "sims": urls})
        try:
            summary = run(config, resume=args.resume)
        except RunExists as exc:
            print(f"chaser train: {exc}", file=sys.stderr)
            return 2
        except CheckpointError as exc:  # a full disk: say so; what is on disk is whole
            print(
                f"chaser train: {exc}; that file keeps its previous version (writes are "
                "atomic): free some space and rerun with --resume",
                file=sys.stderr,
            )
            return 1
    print(json.dumps(summary, indent=2))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from trainer_client.evaluate import EvalConfig, EvalError, evaluate
    from trainer_client.policy import PolicyError

    fields = {
        "policy": args.policy,
        "compare": args.compare,
        "obs": args.obs,
        "scenery": args.scenery,
        "scenarios": split_list(args.scenario),
        "episodes": args.episodes,
        "out": args.out,
        "train_run": args.train_run,
        "frames": not args.no_frames,
    }
    if args.no_track or args.track_fraction is not None:  # validated with the rest
        fields["track"] = track_fields(args)
    if args.seed is not None:
        fields["seed"] = args.seed
    with sim_urls(args.sim) as urls, detector_url(args.detector, args.obs) as detector:
        if detector is not None:
            fields["detector"] = detector
        try:
            metrics = evaluate(EvalConfig.model_validate({**fields, "sims": urls}))
        except (ValidationError, EvalError, PolicyError) as exc:
            print(f"chaser eval: {exc}", file=sys.stderr)
            return 2
    per_scenario = {name: entry["scenarios"] for name, entry in metrics["controllers"].items()}
    if args.json:
        print(json.dumps(per_scenario, indent=2))
    else:
        print_summary(per_scenario)
        print(f"report: {metrics['report']}")
    return 0


def print_summary(per_scenario: dict[str, dict[str, dict[str, float]]]) -> None:
    """Tracking accuracy per scenario, one column per controller."""
    names = list(per_scenario)
    scenarios = list(next(iter(per_scenario.values())))
    print(f"{'scenario':<16}" + "".join(f"{n:>10}" for n in names) + "   (tracking accuracy)")
    for s in scenarios:
        cells = "".join(f"{100 * per_scenario[n][s]['tracking_accuracy']:>9.1f}%" for n in names)
        print(f"{s:<16}{cells}")


def _fly(args: argparse.Namespace) -> int:
    import logging

    from pydantic import ValidationError

    from trainer_client.box_sources import (
        BoxSource,
        BoxSourceError,
        CameraFrames,
        DetectorBoxes,
        FrameSource,
        SimFrames,
        SimOracleBoxes,
        find_vehicle_env,
    )
    from trainer_client.mavlink_bridge import Bridge, BridgeConfig, flight_controller
    from trainer_client.policy import PolicyError

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if args.camera and args.sim:
        print("chaser fly: give --camera or --sim, not both", file=sys.stderr)
        return 2
    if args.camera and not args.detector:
        print("chaser fly: --camera needs --detector (a detector service URL)", file=sys.stderr)
        return 2
    if not args.camera and not args.sim:
        print(
            "chaser fly: give --sim URL (the sim's vehicle) or --camera DEVICE --detector URL",
            file=sys.stderr,
        )
        return 2
    try:
        config = BridgeConfig(
            mavlink=args.mavlink,
            altitude_m=args.altitude,
            rate_hz=args.rate,
            duration_s=args.duration,
            land_wait_s=args.land_wait,
        )
        track = TrackHysteresis.model_validate(track_fields(args))
        controller, env = flight_controller(args.policy)
        source: BoxSource
        if args.sim:
            env_id = args.env or find_vehicle_env(args.sim)
            if args.detector:
                source = DetectorBoxes(SimFrames(args.sim, env_id), args.detector, track=track)
            else:
                source = SimOracleBoxes(args.sim, env_id)
        else:
            frames: FrameSource = CameraFrames(args.camera)
            source = DetectorBoxes(frames, args.detector, track=track)
    except (ValidationError, PolicyError, BoxSourceError) as exc:
        print(f"chaser fly: {exc}", file=sys.stderr)
        return 2
    print(f"flying {controller.name} on {args.mavlink}, boxes from {source.name}", file=sys.stderr)
    report = Bridge(config, controller, env, source).fly()
    print(report.model_dump_json(indent=2))
    return 0 if report.reason in ("duration", "interrupted") else 1
