"""Detector latency, side by side in one run: in-process vs the HTTP service.

Prints one JSON object:

* ``in_process``: ``Detector.detect_batch`` per frame (ms) at 160x120, 320x240 and
  640x480, batch 1 and batch 16, under ``torch.set_num_threads(1)`` (one core);
* ``with_a_drone``: one rendered 160x120 sim frame with the intruder in view (noise
  frames hold few peaks, so a second stage seldom runs on them), with the weights'
  second stage (edge head or crop stage) on and off, in alternating rounds: what it
  costs per frame;
* ``compiled_against_eager``: the same weights with and without the compiled graphs
  (the default runtime's: ``inference_runtime``) at 160x120, in alternating rounds:
  what compiling saves per frame;
* ``bf16_against_fp32``: the same weights with the convolutions in bfloat16 and in
  float32 (``Detector(precision=)``) at 160x120, in alternating rounds: what the
  CPU's native bfloat16 saves per frame (null, with the reason, on a CPU without it);
* ``onnxruntime_against_torch``: the same weights in float32 with the compiled graphs
  run by ONNX Runtime and by PyTorch's TorchScript (``Detector(runtime=)``) at
  160x120, in alternating rounds: what ``auto``'s choice of ONNX Runtime saves;
* ``against`` (with ``--against FILE``): a second weights file beside the first at
  160x120, in alternating rounds: what another architecture costs per frame;
* ``render_mask``: the detector mode's render (RGB and segmentation mask, the drone's
  box read from it) against the RGB alone, at 160x120 and 320x240, in alternating
  rounds: what ``drone_box`` costs the vision loop per frame;
* ``http``: the round trip through ``DetectorClient`` to a real loopback
  ``chaser detector serve`` (1 worker, 1 torch thread), raw RGB and PNG (client-side
  PNG encoding reported apart), the batch endpoint per frame, and the service's own
  ``latency_ms`` so the transport overhead can be read off.

The frames are uniform noise, the worst case for PNG (it does not compress): a
rendered sim frame makes a smaller PNG, so ``png_*`` are upper bounds.

Medians over repeated calls, with p90 beside them; the ratios are the figures to
compare across machines (these machines are noisy). The weights are ``--weights``
if given, else the shipped file if present, else a seeded fresh ``CenterNet``
(latency does not depend on the weights' values, only on the architecture).

    python bench/detector.py [--weights FILE] [--against FILE] [--budget 2.0]
"""

from __future__ import annotations

import argparse
import functools
import importlib.metadata
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from detector_service.client import DetectorClient
from detector_service.cpu import BF16_CPU_FLAGS, native_bf16
from detector_service.local_server import LocalDetectorServer
from detector_service.model import CenterNet, Detector, load_weights, save_weights
from detector_service.onnx_graphs import onnxruntime_installed
from detector_service.settings import DEFAULT_WEIGHTS

SIZES = ((160, 120), (320, 240), (640, 480))
BATCHES = (1, 16)
TARGET_160_MS = 2.0
"""Issue 3's target: at most 2 ms per 160x120 frame on one core."""
VISION_SIZES = ((160, 120), (320, 240))
VISION_TARGET = 80.0
"""Issue 3: env steps/s of one sim worker in detector mode at 160x120."""
MAX_REPS = 500


def timed(fn: Callable[[], object], budget_s: float, min_reps: int = 5) -> list[float]:
    """Seconds per call of ``fn``: at least ``min_reps`` calls, then until the budget is spent."""
    fn()  # warm-up: first-call allocations and lazy initialisation
    times: list[float] = []
    deadline = time.perf_counter() + budget_s
    while len(times) < MAX_REPS and (len(times) < min_reps or time.perf_counter() < deadline):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def summary(times_s: list[float], per: int = 1) -> dict[str, float]:
    """Median and p90 in ms per frame (``per`` frames in each timed call)."""
    ms = sorted(t * 1e3 / per for t in times_s)
    return {
        "median_ms": round(statistics.median(ms), 3),
        "p90_ms": round(ms[min(len(ms) - 1, int(0.9 * len(ms)))], 3),
        "reps": len(ms),
    }


def frames(width: int, height: int, n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(n)]


def in_process(detector: Detector, budget_s: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for width, height in SIZES:
        for batch in BATCHES:
            images = frames(width, height, batch)
            times = timed(functools.partial(detector.detect_batch, images), budget_s)
            out[f"{width}x{height}_batch{batch}"] = summary(times, batch)
    return out


def over_http(url: str, budget_s: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with DetectorClient(url, timeout_s=30.0) as client:
        for width, height in SIZES:
            image = frames(width, height, 1)[0]
            server_ms: list[float] = []

            def raw_call(image: np.ndarray = image, server_ms: list[float] = server_ms) -> None:
                server_ms.append(client.detect_response(image).latency_ms)

            raw_times = timed(raw_call, budget_s)
            bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            encode_times = timed(functools.partial(cv2.imencode, ".png", bgr), budget_s / 4)
            data = bytes(cv2.imencode(".png", bgr)[1])
            png_call = functools.partial(client.detect_encoded, data, "image/png")
            png_times = timed(png_call, budget_s)
            out[f"{width}x{height}"] = {
                "raw_rgb_round_trip": summary(raw_times),
                "server_latency_median_ms": round(statistics.median(server_ms), 3),
                "png_round_trip": summary(png_times),
                "png_client_encode": summary(encode_times),
                "png_bytes": len(data),
            }
        batch = frames(160, 120, 16)
        out["160x120_batch16_endpoint"] = summary(
            timed(lambda: client.detect_batch(batch), budget_s), 16
        )
    return out


def drone_frame(width: int = 160, height: int = 120) -> np.ndarray:
    """A sim frame with the intruder in view: the env's first frame after a seeded reset."""
    from sim_server.env import first_frame

    return first_frame(width, height, seed=3)


def alternating(
    calls: Mapping[str, Callable[[], object]], budget_s: float, rounds: int = 3, per: int = 1
) -> dict[str, list[float]]:
    """Median ms per frame of each call in each of ``rounds`` rounds, the calls taking
    turns: a machine that slows down mid-run slows them all, so their ratio holds."""
    medians: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            medians[name].append(summary(timed(call, budget_s / rounds), per)["median_ms"])
    return medians


def with_a_drone(model: CenterNet, budget_s: float) -> dict[str, Any]:
    """Batch-1 ms on a 160x120 frame holding the drone, the weights' second stage (edge
    head or crop stage) on against off: what it costs a frame."""
    frame = drone_frame()
    detectors = {
        "both_stages": Detector(model),
        "first_stage": Detector(model, refine=False, crop_stage=False),
    }
    medians = alternating(
        {name: functools.partial(d.detect, frame) for name, d in detectors.items()}, budget_s
    )
    on, off = statistics.median(medians["both_stages"]), statistics.median(medians["first_stage"])
    return {
        "has_edge_head": model.refine is not None,
        "has_crop_stage": model.crops is not None,
        "boxes": len(detectors["both_stages"].detect(frame)),
        "both_stages_median_ms": round(on, 3),
        "first_stage_median_ms": round(off, 3),
        "rounds_ms": medians,
        "second_stage_cost_ms": round(on - off, 3),
    }


def side_by_side(detectors: Mapping[str, Detector], budget_s: float) -> dict[str, Any]:
    """160x120 ms per frame of two detectors, taking turns: batch 1 and 16 on noise
    frames, and batch 1 on the frame holding the drone; the ratio is second to first."""
    out: dict[str, Any] = {}
    first, second = detectors
    drone = drone_frame()
    cases = {
        "batch1": (frames(160, 120, 1), 1),
        "batch16": (frames(160, 120, 16), 16),
        "with_a_drone": ([drone], 1),
    }
    for case, (images, per) in cases.items():
        calls = {name: functools.partial(d.detect_batch, images) for name, d in detectors.items()}
        medians = alternating(calls, budget_s, per=per)
        mine, theirs = statistics.median(medians[first]), statistics.median(medians[second])
        out[f"160x120_{case}"] = {
            f"{first}_median_ms": round(mine, 3),
            f"{second}_median_ms": round(theirs, 3),
            f"{second}_to_{first}": round(theirs / mine, 3),
            "rounds_ms": medians,
        }
    return out


def render_mask(budget_s: float) -> dict[str, Any]:
    """ms per frame of the detector mode's render (RGB, the segmentation mask and the
    drone's box from it, for ``drone_box``) against the RGB alone, in alternating rounds,
    at the vision loop's sizes."""
    from shared_schemas.config import EnvConfig
    from sim_server.env import ChaseEnv

    out: dict[str, Any] = {}
    for w, h in VISION_SIZES:
        env = ChaseEnv(EnvConfig.model_validate({"camera": {"width": w, "height": h}, "seed": 3}))
        env.reset()
        client, pose = env.world.client, env.camera.pose(env.chaser.read())
        medians = alternating(
            {
                "rgb": functools.partial(env.camera.render, client, pose),
                "rgb_and_mask": functools.partial(
                    env.camera.render_with_box, client, pose, env.intruder.body
                ),
            },
            budget_s,
        )
        env.close()
        rgb, both = statistics.median(medians["rgb"]), statistics.median(medians["rgb_and_mask"])
        out[f"{w}x{h}"] = {
            "rgb_median_ms": round(rgb, 3),
            "rgb_and_mask_median_ms": round(both, 3),
            "mask_to_rgb": round(both / rgb, 3),
            "rounds_ms": medians,
        }
    return out


def vision_loop(url: str, steps: int) -> dict[str, Any]:
    """Env steps/s of one sim env (one sim worker's loop): physics, render, detect over
    HTTP, observe; beside the same env under the oracle (no frame at all), and in the
    detector mode over textured scenery (the textures cost render time). The three
    envs step in turn, each timed on its own, so a change in the machine's load
    between them does not show up as a ratio."""
    from shared_schemas.config import EnvConfig
    from sim_server.env import ChaseEnv

    runs = {
        "oracle": ("oracle", "plain"),
        "detector": ("detector", "plain"),
        "textured": ("detector", "textured"),
    }
    out: dict[str, Any] = {}
    for w, h in VISION_SIZES:
        envs = {
            name: ChaseEnv(
                EnvConfig.model_validate(
                    {
                        "camera": {"width": w, "height": h},
                        "seed": 3,
                        "scenario": "straight",
                        "observation_mode": mode,
                        "detector": {"url": url},
                        "scenery": scenery,
                    }
                )
            )
            for name, (mode, scenery) in runs.items()
        }
        seconds = dict.fromkeys(envs, 0.0)
        latencies: list[float] = []
        for env in envs.values():
            env.reset()
        for _ in range(steps):
            for name, env in envs.items():
                start = time.perf_counter()
                _, _, terminated, truncated, info = env.step(np.zeros(4))
                if terminated or truncated:
                    env.reset()
                seconds[name] += time.perf_counter() - start
                if name == "detector" and info["detector_latency_ms"] is not None:
                    latencies.append(info["detector_latency_ms"])
        for env in envs.values():
            env.close()
        rates = {name: steps / seconds[name] for name in envs}
        out[f"{w}x{h}"] = {
            "oracle_steps_per_s": round(rates["oracle"], 1),
            "detector_steps_per_s": round(rates["detector"], 1),
            "textured_detector_steps_per_s": round(rates["textured"], 1),
            "detect_round_trip_median_ms": round(float(np.median(latencies)), 3),
            "detector_to_oracle": round(rates["detector"] / rates["oracle"], 3),
            "textured_to_plain_detector": round(rates["textured"] / rates["detector"], 3),
            "target_steps_per_s": VISION_TARGET if (w, h) == (160, 120) else None,
        }
    return out


def _version(package: str) -> str | None:
    """``package``'s installed version, None where it is not installed."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def load_or_make(weights: Path | None, scratch: Path) -> tuple[Path, str]:
    """A weights file to bench, and where it came from."""
    if weights is not None:
        return weights, str(weights)
    if DEFAULT_WEIGHTS.exists():
        return DEFAULT_WEIGHTS, "shipped"
    torch.manual_seed(0)
    path = scratch / "fresh.pt"
    save_weights(path, CenterNet())
    return path, "fresh CenterNet (no shipped weights yet; latency is the architecture's)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument(
        "--against", type=Path, default=None, help="a second weights file timed beside them"
    )
    parser.add_argument("--budget", type=float, default=2.0, help="seconds per measurement")
    parser.add_argument("--vision-steps", type=int, default=300, help="env steps per mode")
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as scratch:
        path, source = load_or_make(args.weights, Path(scratch))
        model = load_weights(path)
        detector = Detector(model)
        local = in_process(detector, args.budget)
        drone = with_a_drone(model, args.budget)
        compiled = side_by_side(
            {"compiled": detector, "eager": Detector(model, compiled=False)}, args.budget
        )
        precisions = (
            side_by_side(
                {
                    "fp32": Detector(model, precision="fp32"),
                    "bf16": Detector(model, precision="bf16"),
                },
                args.budget,
            )
            if native_bf16()
            else {"skipped": f"this CPU has no native bfloat16 ({' or '.join(BF16_CPU_FLAGS)})"}
        )
        runtimes = (
            side_by_side(
                {
                    "torch": Detector(model, precision="fp32", runtime="torch"),
                    "onnxruntime": Detector(model, precision="fp32", runtime="onnxruntime"),
                },
                args.budget,
            )
            if onnxruntime_installed()
            else {"skipped": "onnxruntime is not installed"}
        )
        compared = (
            side_by_side(
                {"weights": detector, "against": Detector(load_weights(args.against))},
                args.budget,
            )
            if args.against
            else None
        )
        with LocalDetectorServer(path) as url:
            http = over_http(url, args.budget)
            vision = vision_loop(url, args.vision_steps)
        mask = render_mask(args.budget)
    small = local["160x120_batch1"]["median_ms"]
    ratios = {
        f"{w}x{h}_round_trip_to_in_process": round(
            http[f"{w}x{h}"]["raw_rgb_round_trip"]["median_ms"]
            / local[f"{w}x{h}_batch1"]["median_ms"],
            3,
        )
        for w, h in SIZES
    }
    ratios["160x120_batch16_to_batch1_in_process"] = round(
        local["160x120_batch16"]["median_ms"] / small, 3
    )
    report: dict[str, Any] = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            # The vector unit the kernels run on, and bfloat16: the figures differ by both.
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "native_bf16": native_bf16(),
            "onnxruntime": _version("onnxruntime"),
        },
        "weights": source,
        "parameters": detector.parameters,
        "inference_precision": detector.precision,
        "inference_runtime": detector.runtime,
        "in_process_per_frame": local,
        "with_a_drone": drone,
        "compiled_against_eager": compiled,
        "bf16_against_fp32": precisions,
        "onnxruntime_against_torch": runtimes,
        "http": http,
        "ratios": ratios,
        "target_160x120_ms": TARGET_160_MS,
        "meets_target_160x120": max(small, drone["both_stages_median_ms"]) <= TARGET_160_MS,
        "vision_loop": vision,
        "render_mask": mask,
    }
    if compared is not None:
        report["against"] = {"weights": str(args.against), **compared}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
