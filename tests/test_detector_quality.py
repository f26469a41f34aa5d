"""The shipped detector weights: their card, and how well they see on fresh frames.

The frames here are generated on the spot from seeds no dataset the weights were
trained, validated or tested on ever used, so these numbers are an honest re-check
of the model card, not a copy of it.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from detector_service.card import SHIPPED_CARD, detector_noise, oracle_noise
from detector_service.cpu import BF16_CPU_FLAGS, RequestedPrecision, native_bf16
from detector_service.dataset import DatasetConfig, generate
from detector_service.evaluation import evaluate
from detector_service.local_server import LocalDetectorServer
from detector_service.model import count_parameters, load_weights
from detector_service.settings import DEFAULT_WEIGHTS
from detector_service.train import add_arguments
from detector_service.train_crops import add_arguments as add_crops_arguments
from shared_schemas.config import EnvConfig, TrackHysteresis
from shared_schemas.detector import RequestedRuntime
from sim_server.env import ChaseEnv
from trainer_client.box_sources import DetectorBoxes, SimFrames
from trainer_client.local_server import LocalSimServer
from trainer_client.metrics import box_iou
from trainer_client.pid import PIDController
from trainer_client.sim_client import SimClient

FRESH_SEED = 90_210
"""Never used by ``make detector`` (seed 0) or any other test."""
FRESH_FRAMES = 400
CARD_MARGIN = 0.10
"""How far below the card's test-split figure fresh frames may fall. The 400 frames
come from a hundred-odd episodes, three or four frames each, and frames of one episode are
alike, so their rate's standard error is nearer 3 points than the 2 of independent
frames. It read 6.6, 7.2 and 7.8 points under the card for the three weights shipped
before the present first stage, 4.5 for that first stage alone, 0.4 over it for the
crop stage shipped before and 0.6 under it for the shipped weights, both stages (drawn
with their card's config, which puts the intruder below the chaser in three episodes of
ten)."""
DETECTION_RATE_FLOOR = 0.7
"""Of the held-out frames (3-30 m, boxes 2-10 px tall, labelled with the drone's own
pixels, textured ground in half of them): the card says 88.2 % and these frames 87.6 %
(the first stage alone 80.1 and 75.6 %), below the issue's 99.5 % target, which these
weights miss; the README says why."""
CHASE_FLOORS = {"plain": (140, 0.7), "textured": (120, 0.65)}
"""Frames of a real 150-step chase at 320x240 that the PID, steered by the detector,
keeps in view, and the share of them the detector's box matches, against the oracle's
hull boxes (boxes ~5 px tall). Measured on seed 11: 148 and 90 % over plain scenery,
145 and 84 % over textured scenery (the crop stage shipped before: 147 and 91 %, 146 and
90 %; the first stage alone: 149 and 80 %, 147 and 80 %;
80-85 % and 75-88 % on seeds 11-13; with the 30-epoch weights, at seed 12, the PID kept
the drone in view in 95 frames)."""
TRACK_THRESHOLD = 0.7
"""The link's threshold in the track's test: the shipped weights box every frame of
that chase (seed 11, plain) above their own 0.255 (its lowest confidence 0.27, a
quarter of its frames under 0.69), so only a higher one lets the track take weak
boxes there."""
WEAK_FRAMES_FLOOR = 5
"""Frames of that chase boxed from the track under ``TRACK_THRESHOLD``: measured 12,
so a track that never took a weak box fails."""


@pytest.fixture(scope="module")
def card() -> dict:
    return json.loads(SHIPPED_CARD.read_text())


@pytest.fixture(scope="module")
def fresh_frames(tmp_path_factory: pytest.TempPathFactory, card: dict) -> Path:
    out = tmp_path_factory.mktemp("fresh") / "data"
    # Drawn the way the card's split was (its dataset config: for the shipped weights,
    # textures in half the episodes), from a seed of their own.
    fresh = {"out": out, "seed": FRESH_SEED, "train": 0, "val": 0, "test": FRESH_FRAMES, "calib": 0}
    generate(DatasetConfig.model_validate({**card["dataset"], **fresh}))
    return out


FreshReport = Callable[..., dict[str, Any]]


@pytest.fixture(scope="module")
def fresh_report(fresh_frames: Path) -> FreshReport:
    """The shipped weights' report on the fresh frames, each evaluation run once: what
    ``auto`` resolves to is kept under that precision and runtime too, so a test that
    names them explicitly (float32 on ONNX Runtime, on a CPU without native bfloat16)
    reuses the 400 frames' pass instead of running it again."""
    reports: dict[tuple[str, str], dict[str, Any]] = {}

    def report(
        precision: RequestedPrecision = "auto", runtime: RequestedRuntime = "auto"
    ) -> dict[str, Any]:
        if (precision, runtime) not in reports:
            done = evaluate(
                DEFAULT_WEIGHTS,
                fresh_frames,
                "test",
                threads=1,
                precision=precision,
                runtime=runtime,
            )
            reports[precision, runtime] = done
            reports[done["inference_precision"], done["inference_runtime"]] = done
        return reports[precision, runtime]

    return report


def test_shipped_weights_are_small_and_match_their_card(card: dict) -> None:
    # "A few MB at most" (issue 3): 1.8 MB with the crop stage, 710 KB without.
    assert DEFAULT_WEIGHTS.stat().st_size < 4 << 20
    model = load_weights(DEFAULT_WEIGHTS)
    assert count_parameters(model) == card["parameters"]
    assert card["bytes"] == DEFAULT_WEIGHTS.stat().st_size
    assert model.config.threshold == card["threshold"]
    assert f"--out detector_service/weights/{DEFAULT_WEIGHTS.name}" in card["command"]
    assert card["test"]["visible_frames"] >= 1000
    assert card["dataset"]["test"] == card["test"]["frames"]  # the data it was scored on
    # The digests of every split it was trained, calibrated and scored on, so data
    # rendered again can be checked against them.
    digests = card["dataset_digests"]
    assert set(digests) == {"train", "val", "test", "calib"}
    for split, digest in digests.items():
        assert digest["frames"] == card["dataset"][split], split
        assert all(len(digest[k]) == 64 for k in ("records_sha256", "images_sha256")), split


def test_shipped_threshold_is_set_on_the_calibration_split(card: dict) -> None:
    """Thousands of empty frames, not the validation split's few hundred: on 229 of them
    a second training seed moved the card's figure six points through the threshold."""
    rule = card["threshold_rule"]
    assert rule["split"] == "calib" and rule["empty_frames"] == card["dataset"]["calib"] >= 4000
    sweep = card["threshold_sweep_calib"]
    passing = [r["threshold"] for r in sweep if r["false_alarm_rate"] <= rule["max_false_alarm"]]
    assert passing and card["threshold"] == min(passing)
    assert rule["met"] and rule["false_alarm_rate"] <= rule["max_false_alarm"]
    assert all(r["detection_rate"] is None for r in sweep)  # no drone in any of them


def test_shipped_weights_are_trained_from_scratch_with_textures(card: dict) -> None:
    """Two networks (``make detector``): the first stage from scratch, no ``--init``
    weights, textures in the data, in under an hour; the crop stage over it in under 20
    minutes. On the record's machine, in its slow state for the first, they took 50 and
    2.7 + 8.8 minutes: over the issue's "well under an hour", as docs/detector.md's model
    card says."""
    assert card["dataset"]["texture_prob"] > 0
    assert "--init" not in card["command"] and card["init"] is None
    assert card["train"]["init"] is None
    run = card["run"]
    assert run["stopped_by"] == "epochs"  # the whole cycle, not cut by the clock
    assert run["steps"] == run["schedule_steps"]  # ... and the cycle as planned at the end
    # The clock may have shortened the cycle on the way (the shipped run's did, in its
    # first epochs at 224 images/s); the card keeps by how much, since a run it refitted
    # is one its command gives again in quality, not bit for bit.
    assert 0 < run["shortest_schedule_steps"] <= run["schedule_steps"]
    # The decoding of --cache-frames runs before the training clock; the hour counts it.
    assert card["run"]["seconds"] + card["run"]["decode_seconds"] < 3600
    crops = card["crops"]["run"]
    assert crops["windows_positive"] > 0 and crops["extract_s"] + crops["train_s"] < 1200
    assert card["architecture"]["crop_stage"]["first_stage_threshold"] == 0.31  # its card's


def test_card_command_repeats_the_recorded_training(card: dict) -> None:
    """The card's training command, parsed as ``chaser detector train`` parses it, gives
    the options the weights file recorded when it was trained."""
    prefix = "chaser detector train "
    (command,) = [c for c in card["command"].split(" && ") if c.startswith(prefix)]
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = vars(parser.parse_args(shlex.split(command.removeprefix(prefix))))
    recorded = card["train"]
    options = ("epochs", "batch", "lr", "seed", "threads", "workers", "max_minutes")
    options += ("cache_frames", "precision")
    losses = ("iou_weight", "regress_area", "min_radius", "negative_weight")
    for option in options + losses:
        assert args[option] == recorded[option], option
    # The data the card was made on and keeps the digests of. The run may have read the
    # same frames from another folder (the shipped run's record says data/d2: the data
    # was rendered there and moved), so the record's path is not compared.
    assert str(args["data"]) == card["data"]


def test_card_command_repeats_the_recorded_crop_stage(card: dict) -> None:
    """The card's ``train-crops`` command, parsed as the CLI parses it, gives the options
    the weights file recorded when the crop stage was trained (the shipped one was
    written to a scratch file and copied in, so paths are not compared)."""
    prefix = "chaser detector train-crops "
    (command,) = [c for c in card["command"].split(" && ") if c.startswith(prefix)]
    parser = argparse.ArgumentParser()
    add_crops_arguments(parser)
    args = vars(parser.parse_args(shlex.split(command.removeprefix(prefix))))
    recorded = card["crops"]["config"]
    for option in ("epochs", "batch", "lr", "seed", "threads", "jitter_windows", "precision"):
        assert args[option] == recorded[option], option
    for option in ("width", "window", "downsamples", "top_k"):
        assert (
            args[option] == recorded["stage"][option] == card["architecture"]["crop_stage"][option]
        ), option
    assert str(args["out"]) == f"detector_service/weights/{DEFAULT_WEIGHTS.name}"


def test_detection_rate_on_fresh_frames(fresh_report: FreshReport, card: dict) -> None:
    report = fresh_report()
    assert report["visible_frames"] >= 0.8 * FRESH_FRAMES
    assert report["detection_rate"] >= DETECTION_RATE_FLOOR, report
    assert report["detection_rate"] >= card["test"]["detection_rate"] - CARD_MARGIN, report
    # The card's false-alarm rate on its calibration frames, plus three binomial standard
    # errors of a rate over this draw's few empty frames (44 for the shipped weights, which
    # box 5 of them: a rate of 5 % gives 2.2 +- 1.4 such frames).
    expected, empty = card["threshold_rule"]["false_alarm_rate"], report["negative_frames"]
    assert empty >= 20, report
    limit = expected + 3.0 * math.sqrt(expected * (1.0 - expected) / empty)
    assert report["negative_false_alarm_rate"] <= limit, (limit, report)


@pytest.mark.skipif(
    not native_bf16(),
    reason=f"needs a CPU with native bfloat16 ({' or '.join(BF16_CPU_FLAGS)}): elsewhere "
    "auto serves float32, and emulated bfloat16 takes minutes over these frames",
)
def test_bfloat16_boxes_the_drones_float32_boxes(fresh_report: FreshReport) -> None:
    """``auto`` serves the convolutions in bfloat16 where the CPU has it natively; on
    the same fresh frames it must find what float32 finds (on the card's test split:
    1 583 drones against 1 582 of 1 793, at the same threshold). Where bfloat16 is
    emulated it is never served (``auto`` takes float32), and over these frames it took
    115 s against the whole suite's 13 min on an AVX2-only CPU; the unit tests of
    ``test_detector_model.py`` still run the bfloat16 detector there."""
    fp32, bf16 = fresh_report("fp32"), fresh_report("bf16")
    assert (fp32["inference_precision"], bf16["inference_precision"]) == ("fp32", "bf16")
    drones = fp32["visible_frames"]
    assert abs(bf16["misses"]["found"] - fp32["misses"]["found"]) <= 0.01 * drones, (fp32, bf16)
    assert bf16["mean_iou"] == pytest.approx(fp32["mean_iou"], abs=0.01)
    empty = fp32["negative_frames"]
    alarms = [round(r["negative_false_alarm_rate"] * empty) for r in (fp32, bf16)]
    assert abs(alarms[0] - alarms[1]) <= 1, alarms


def test_onnxruntime_boxes_the_drones_torch_boxes(fresh_report: FreshReport) -> None:
    """``auto`` runs float32 on ONNX Runtime where it is installed; on the same fresh
    frames it must find what PyTorch's graphs find (on the card's test split: the same
    1 582 drones and misses, the mean IoU equal to 1e-5)."""
    mine, theirs = fresh_report("fp32", "onnxruntime"), fresh_report("fp32", "torch")
    assert (mine["inference_runtime"], theirs["inference_runtime"]) == ("onnxruntime", "torch")
    assert sum(abs(mine["misses"][k] - theirs["misses"][k]) for k in mine["misses"]) <= 2
    assert mine["mean_iou"] == pytest.approx(theirs["mean_iou"], abs=1e-3)
    empty = mine["negative_frames"]
    alarms = [round(r["negative_false_alarm_rate"] * empty) for r in (mine, theirs)]
    assert abs(alarms[0] - alarms[1]) <= 1, alarms


def test_measured_oracle_noise_is_the_cards(card: dict) -> None:
    noise = detector_noise()
    assert noise == oracle_noise(card["test"])
    assert 0.0 < noise.edge_jitter < 0.5
    assert len(noise.miss_rate) == 3
    assert all(0.0 <= q < 1.0 - DETECTION_RATE_FLOOR for _, q in noise.miss_rate)


@pytest.fixture(scope="module")
def detector_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    log = tmp_path_factory.mktemp("det") / "det.log"
    with LocalDetectorServer(DEFAULT_WEIGHTS, log_path=log) as url:
        yield url


def chase_config(
    detector_url: str, scenery: str = "plain", track: bool = True, threshold: float | None = None
) -> EnvConfig:
    """The 150-step chase of these tests: 320x240, seed 11, a straight intruder."""
    return EnvConfig.model_validate(
        {
            "camera": {"width": 320, "height": 240},
            "seed": 11,
            "scenario": "straight",
            "max_steps": 150,
            "observation_mode": "detector",
            "detector": {"url": detector_url, "threshold": threshold, "track": {"enabled": track}},
            "scenery": scenery,
        }
    )


def chase_infos(config: EnvConfig) -> Iterator[dict[str, Any]]:
    """Each step's info of a PID chase steered by what the env observes."""
    env = ChaseEnv(config)
    pid = PIDController()
    state, _ = env.reset()
    pid.reset(0)
    try:
        for _ in range(config.max_steps):
            state, _, terminated, truncated, info = env.step(pid.act(state[None])[0])
            yield info
            if terminated or truncated:
                break
    finally:
        env.close()


@pytest.mark.parametrize("scenery", ["plain", "textured"])
def test_detector_mode_sees_the_intruder_the_pid_chases(detector_url: str, scenery: str) -> None:
    """Render → HTTP → shipped weights → box, for a whole short chase."""
    # Every frame on its own: this is the card's figure of the detector alone.
    config = chase_config(detector_url, scenery, track=False)
    true_boxes, seen_boxes = [], []
    for info in chase_infos(config):
        if info["true_box_px"] is not None:
            true_boxes.append(info["true_box_px"])
            seen = info["observed_box_px"]
            seen_boxes.append(seen if seen is not None else (0.0, 0.0, 0.0, 0.0))
    in_view, matched = CHASE_FLOORS[scenery]
    assert len(true_boxes) >= in_view  # the PID, steered by the detector, kept it in view
    ious = box_iou(np.array(seen_boxes), np.array(true_boxes))
    assert float(np.mean(ious >= 0.5)) >= matched


def test_the_track_takes_weak_boxes_on_the_drone_only(detector_url: str) -> None:
    """``TrackHysteresis`` in a real chase with the shipped weights: the frames whose
    drone scored under the threshold, boxed from the track, are all on the drone. The
    link's threshold is ``TRACK_THRESHOLD``, over the weights' own, so that the drone's
    confidence dips under it."""
    threshold = TRACK_THRESHOLD
    assert threshold > load_weights(DEFAULT_WEIGHTS).config.threshold
    weak = 0
    config = chase_config(detector_url, threshold=threshold)  # the track on, as by default
    for info in chase_infos(config):
        confidence = info["detection_confidence"]
        if confidence is not None and confidence < threshold:
            assert confidence >= TrackHysteresis().threshold_fraction * threshold
            drone = info["drone_box_px"]
            assert drone is not None  # a weak box where no drone is: the track went astray
            iou = box_iou(np.array([info["observed_box_px"]]), np.array([drone]))[0]
            assert iou > 0.0
            weak += 1
    assert weak >= WEAK_FRAMES_FLOOR


def test_the_bridges_detector_source_boxes_the_sims_intruder(
    detector_url: str, tmp_path: Path
) -> None:
    """``chaser fly --sim URL --detector URL``'s box source: the sim's JPEG frame, the
    shipped weights over HTTP, the model's own threshold from ``GET /v1/info``. The env
    is in detector mode only so that its reset reports the drone's own box, what the
    detector is trained to draw (the hull box is up to a pixel wider a side)."""
    config = EnvConfig.model_validate(
        {
            "camera": {"width": 320, "height": 240},
            "seed": 11,
            "scenario": "straight",
            "observation_mode": "detector",
            "detector": {"url": detector_url},
        }
    )
    with LocalSimServer(log_path=tmp_path / "sim.log") as sim_url, SimClient(sim_url) as sim:
        env_id = sim.create_env(config).env_id
        truth = sim.reset(env_id, seed=11).info.drone_box
        assert truth is not None
        source = DetectorBoxes(SimFrames(sim_url, env_id), detector_url, track=TrackHysteresis())
        try:
            reading = source.read()
        finally:
            source.close()
    assert reading.box is not None
    drone = [truth.x_low, truth.y_low, truth.x_high, truth.y_high]
    assert box_iou(np.array([reading.box]), np.array([drone]))[0] >= 0.5
