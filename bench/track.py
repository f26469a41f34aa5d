"""The detector's track (``TrackHysteresis``) against every frame on its own, on the
same frames.

A PID steered by the exact (oracle) box chases the intruder, so every variant sees
the same frames; each frame goes through the shipped weights down to a low confidence
once, and ``BoxTrack`` is replayed over those candidates for each setting. Prints one
JSON object with, per scenery:

* ``frames_in_view`` and ``frames_without_drone``;
* ``every_frame_on_its_own``: the detection rate against the drone's own pixels and
  against the hull box (IoU >= 0.5, as SPEC §2);
* ``settings``: for each (threshold_fraction, gate), the same two rates, the weak boxes
  taken (under the detector's threshold), how many of them miss the drone's pixels
  altogether, and how many fall in frames without a drone.

    python bench/track.py [--seeds 101,102,103] [--steps 300] [--scenery plain,textured]

On the dev machine the defaults took 4.4 min over plain scenery and 7.5 over textured
(beside an evaluation). The seeds are not the evaluation's (``trainer_client.evaluate``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import time
from dataclasses import dataclass
from typing import Any

import torch

from detector_service.evaluation import IOU_HIT, iou
from detector_service.model import Detector
from detector_service.refine import Box
from detector_service.settings import DEFAULT_WEIGHTS
from detector_service.track import BoxTrack
from shared_schemas.config import EnvConfig, TrackHysteresis
from shared_schemas.detector import DetectedBox
from sim_server.env import ChaseEnv
from trainer_client.pid import PIDController

SCENARIOS = (
    "straight",
    "zigzag",
    "circular",
    "sinusoidal",
    "random",
    "high_speed",
    "varying_speed",
    "occlusion",
)
CAMERA = {"width": 320, "height": 240}
"""The detector-mode evaluation's frame size."""
CANDIDATE_FLOOR = 0.05
"""The confidence down to which each frame's boxes are kept for the replays."""
FRACTIONS = (0.25, 0.5, 0.75)
GATES = (1.0, 2.0, 3.0)


@dataclass(frozen=True, slots=True)
class Frame:
    hull: Box | None
    drone: Box | None
    candidates: list[DetectedBox]


def record(detector: Detector, scenario: str, seed: int, steps: int, scenery: str) -> list[Frame]:
    """One oracle-steered chase: each frame's candidates and both true boxes."""
    config = EnvConfig.model_validate(
        {
            "camera": CAMERA,
            "seed": seed,
            "scenario": scenario,
            "max_steps": steps,
            "scenery": scenery,
        }
    )
    env = ChaseEnv(config)
    pid = PIDController()
    state, _ = env.reset(seed=seed)
    pid.reset(0)
    frames = []
    for _ in range(steps):
        state, _, terminated, truncated, _ = env.step(pid.act(state[None])[0])
        if terminated or truncated:
            break
        hull = env.true_box_px
        pose = env.camera.pose(env.chaser.read())
        # One render for the frame and the drone's own box, as the env's detector mode.
        frame, drawn = env.camera.render_with_box(env.world.client, pose, env.intruder.body)
        drone = drawn if hull is not None else None
        found = detector.detect(frame, CANDIDATE_FLOOR)
        candidates = [
            DetectedBox(
                x_low=d.x_low,
                y_low=d.y_low,
                x_high=d.x_high,
                y_high=d.y_high,
                confidence=min(d.confidence, 1.0),
            )
            for d in found
        ]
        frames.append(Frame(hull, drone, candidates))
    env.close()
    return frames


def replay(chases: list[list[Frame]], hysteresis: TrackHysteresis, threshold: float) -> dict:
    in_view = on_drone = on_hull = weak = weak_off_drone = weak_no_drone = 0
    for frames in chases:
        track = BoxTrack(hysteresis, threshold)
        for frame in frames:
            chosen = track.choose(frame.candidates)
            box = (
                None
                if chosen is None
                else (chosen.x_low, chosen.y_low, chosen.x_high, chosen.y_high)
            )
            is_weak = chosen is not None and chosen.confidence < threshold
            if frame.hull is None:
                weak_no_drone += is_weak
                continue
            in_view += 1
            on_drone += (
                box is not None and frame.drone is not None and iou(box, frame.drone) >= IOU_HIT
            )
            on_hull += box is not None and iou(box, frame.hull) >= IOU_HIT
            if is_weak:
                weak += 1
                assert box is not None
                weak_off_drone += frame.drone is None or iou(box, frame.drone) == 0.0
    return {
        "drone_detection_rate": on_drone / max(in_view, 1),
        "detection_rate": on_hull / max(in_view, 1),
        "weak_boxes": weak,
        "weak_boxes_off_the_drone": weak_off_drone,
        "weak_boxes_without_a_drone": weak_no_drone,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="101,102,103")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--scenery", default="plain,textured")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    detector = Detector.from_file(DEFAULT_WEIGHTS)
    threshold = detector.default_threshold
    seeds = [int(s) for s in args.seeds.split(",")]
    result: dict[str, Any] = {
        "machine": platform.processor() or platform.machine(),
        "weights": DEFAULT_WEIGHTS.name,
        "threshold": threshold,
        "default": TrackHysteresis().model_dump(),
        "camera": CAMERA,
        "seeds": seeds,
        "steps": args.steps,
    }
    for scenery in args.scenery.split(","):
        start = time.perf_counter()
        chases = [
            record(detector, scenario, seed, args.steps, scenery)
            for scenario in args.scenarios.split(",")
            for seed in seeds
        ]
        off = replay(chases, TrackHysteresis(enabled=False), threshold)
        settings = []
        for fraction, gate in itertools.product(FRACTIONS, GATES):
            hysteresis = TrackHysteresis(threshold_fraction=fraction, gate=gate)
            settings.append(
                {"threshold_fraction": fraction, "gate": gate}
                | replay(chases, hysteresis, threshold)
            )
        frames = [f for chase in chases for f in chase]
        result[scenery] = {
            "frames_in_view": sum(f.hull is not None for f in frames),
            "frames_without_drone": sum(f.hull is None for f in frames),
            "every_frame_on_its_own": {
                k: off[k] for k in ("drone_detection_rate", "detection_rate")
            },
            "settings": settings,
            "seconds": round(time.perf_counter() - start, 1),
        }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
