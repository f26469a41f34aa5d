"""``chaser demo``: a short session against a local sim server, reported in plain words.

Until the trainer lands this flies a simple visual-servo rule (turn toward the
box, climb toward it, speed up while it is small) so a newcomer sees the whole
loop work: create an env, reset, step over HTTP, save the chaser's view.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from shared_schemas.config import EnvConfig, ScenarioName
from shared_schemas.sim import Observation
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient


def servo_action(obs: Observation) -> list[float]:
    """A proportional visual servo in the policy's [-1, 1]^4 action space."""
    if not obs.visible:
        return [0.0, 0.0, 0.0, 0.6]  # search: turn in place
    ex = (obs.x_low + obs.x_high) / 2.0 - 0.5
    ey = (obs.y_low + obs.y_high) / 2.0 - 0.5
    width = obs.x_high - obs.x_low
    forward = 1.0 if width < 0.06 else 0.5 if width < 0.12 else 0.1
    return [forward, 0.0, max(-1.0, min(1.0, -3.0 * ey)), max(-1.0, min(1.0, -4.0 * ex))]


def run_demo(url: str, steps: int, out: Path, scenario: ScenarioName, seed: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with SimClient(url) as client:
        info = client.info()
        print(f"sim server {url}: {info.service} {info.version}, {len(info.scenarios)} scenarios")
        created = client.create_env(EnvConfig(scenario=scenario, seed=seed))
        env_id = created.env_id
        cam = created.camera
        print(f"created env {env_id}: camera {cam.width}x{cam.height}, fx={cam.fx:.1f} px")
        reset = client.reset(env_id)
        start = out / "frame_start.png"
        start.write_bytes(client.render(env_id, boxes=True))
        obs = reset.observation
        total = 0.0
        seen = 0
        distances = []
        done_step = steps
        for i in range(steps):
            result = client.step(env_id, servo_action(obs))
            obs = result.observation
            total += result.reward
            seen += result.info.visible
            distances.append(result.info.distance_m)
            if result.terminated or result.truncated:
                done_step = i + 1
                break
        end = out / "frame.png"
        end.write_bytes(client.render(env_id, boxes=True))
        client.delete_env(env_id)
    print(f"scenario {reset.info.scenario.value}: {done_step} steps of {created.config.dt} s")
    print(f"intruder in view {seen}/{done_step} steps, total reward {total:.1f}")
    print(f"mean distance {statistics.fmean(distances):.1f} m, last {distances[-1]:.1f} m")
    print(f"saved the chaser's view: {start} and {end}")


def main(args: argparse.Namespace) -> int:
    if args.sim:
        run_demo(args.sim, args.steps, Path(args.out), ScenarioName(args.scenario), args.seed)
        return 0
    print("starting a sim server on loopback ...")
    with LocalSimServer() as url:
        run_demo(url, args.steps, Path(args.out), ScenarioName(args.scenario), args.seed)
    return 0
