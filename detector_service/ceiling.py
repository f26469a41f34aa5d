"""How much light the drone adds to a frame, against the sensor's noise: a ceiling on
any detector's rate on a split, and a detector's rate by that measure.

The dataset renders every frame, then adds the sensor's noise (Gaussian, ``noise_sigma``
grey levels, independent per pixel and channel) and rounds to whole grey levels. So the
drone's whole trace in a frame is the difference ``s`` between the frame rendered with
it and the same frame rendered without it, before the noise: the same camera, light,
haze, exposure and blur, which this module renders again from the split's own seed.
An observer told exactly what the drone looks like, where it is and what is behind it
(in detection theory, the ideal observer for a signal known exactly on a background
known exactly) cannot tell the frame from its empty twin better than a test statistic
normal with unit variance whose mean shifts by

    d' = |s| / sigma,   sigma^2 = noise_sigma^2 + 1/12 (the rounding),

which at a false-alarm rate ``alpha`` finds the drone with probability
``Phi(d' - Phi^-1(1 - alpha))``. No detector knows as much, none needs fewer false
alarms than the card's rule allows (a box on 5 % of the empty frames), and "found" asks
more than "seen" (a box at IoU 0.5): the mean of that probability over a split's drones
is a ceiling on its detection rate, for a detector that holds its false-alarm rate on
every kind of empty scene alike (what the card's rule over mixed scenes stands for).
JPEG (30 % of the frames) removes light, so it is left out, which only raises the
ceiling. ``search`` scores the same observer looking for the drone in every cell of the
detector's stride-4 grid at once: a nearer figure of what finding a drone anywhere in
the frame costs, not a bound.

``chaser detector ceiling --data D [--split test] [--weights W]`` prints the ceiling, the
quantiles of d' and the weights' detection rate by d' bucket as JSON; the frames are
rendered again and must equal the split's files byte for byte (``CeilingError`` if not).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np
import pybullet as p

from detector_service.card import MAX_FALSE_ALARM
from detector_service.data import YoloDataset
from detector_service.dataset import (
    CONFIG_FILE,
    SPLITS,
    DatasetConfig,
    camera_effects,
    generate,
    hide_intruder,
    render_scene,
)
from detector_service.evaluation import bucket_of, miss_kind
from detector_service.model import Detector, DetectorConfig, DetectorError, load_weights
from detector_service.settings import DEFAULT_WEIGHTS
from sim_server.env import ChaseEnv

ROUNDING_VARIANCE = 1.0 / 12.0
"""The variance, in grey levels squared, of rounding a uniformly spread value to a whole
level: the noise floor of a frame drawn with no sensor noise."""
SEARCH_STRIDE = DetectorConfig().stride
"""``search``'s grid: the detector's output cells."""
DPRIME_BUCKETS: tuple[tuple[str, float, float], ...] = (
    ("<16", 0.0, 16.0),
    ("16-32", 16.0, 32.0),
    ("32-64", 32.0, 64.0),
    ("64-128", 64.0, 128.0),
    ("128-256", 128.0, 256.0),
    ("256+", 256.0, math.inf),
)
"""From 8 the ideal observer finds 99.9 % of the drones even searching every cell of a
640x480 frame; the buckets above it sort the drones by how strong a trace they leave,
which is what the detector's rate follows."""
SCENERY = ("textured", "plain")
"""``report``'s split of each bucket: the episode's ground and façades textured or not."""


class CeilingError(Exception):
    """A split that cannot be rendered again as it was written, or has no drone."""


@dataclass(frozen=True, slots=True)
class DroneTrace:
    """The drone's trace in one frame of a split."""

    image: str
    """The frame's path in the dataset, as its record gives it."""
    width: int
    height: int
    energy: float
    """``|s|^2``: the squared grey-level differences summed over pixels and channels."""
    noise_sigma: float
    """The frame's sensor noise, grey levels, rounding included."""

    @property
    def dprime(self) -> float:
        return math.sqrt(self.energy) / self.noise_sigma

    def known(self, false_alarm: float = MAX_FALSE_ALARM) -> float:
        """The ideal observer's chance of finding the drone where it is."""
        return detection_probability(self.dprime, 1, false_alarm)

    def search(self, false_alarm: float = MAX_FALSE_ALARM) -> float:
        """The same observer's chance when it looks in every cell of the frame at once."""
        cells = math.ceil(self.width / SEARCH_STRIDE) * math.ceil(self.height / SEARCH_STRIDE)
        return detection_probability(self.dprime, cells, false_alarm)


def detection_probability(dprime: float, places: int, false_alarm: float) -> float:
    """``Phi(d' - t)``, where ``t`` keeps the chance that any of ``places`` independent
    unit-normal statistics of an empty frame exceeds it at ``false_alarm``."""
    if places < 1 or not 0.0 < false_alarm < 1.0:
        raise ValueError(f"places {places} must be >= 1, false_alarm {false_alarm} in (0, 1)")
    threshold = NormalDist().inv_cdf((1.0 - false_alarm) ** (1.0 / places))
    return NormalDist().cdf(dprime - threshold)


class _TwinRenderer:
    """The ``FrameObserver`` that renders each frame with a drone again, noise-free, with
    and without the drone, from the stream state the frame was drawn from."""

    def __init__(self, config: DatasetConfig) -> None:
        # No noise and no JPEG, yet the same draws: both ranges still draw their numbers.
        self.noise_free = config.model_copy(update={"noise_sigma": (0.0, 0.0), "jpeg_prob": 0.0})
        self.frames: list[DroneTrace] = []

    def __call__(
        self, env: ChaseEnv, state: Mapping[str, Any], factor: int, record: dict[str, Any]
    ) -> None:
        body, client = env.intruder.body, env.world.client
        position, orientation = p.getBasePositionAndOrientation(body, physicsClientId=client)
        linear, angular = p.getBaseVelocity(body, physicsClientId=client)
        with_drone = self._frame(env, state, factor)
        hide_intruder(env)
        try:
            without = self._frame(env, state, factor)
        finally:  # the episode goes on after this frame: put the drone back
            p.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=client)
            p.resetBaseVelocity(body, linear, angular, physicsClientId=client)
        trace = with_drone.astype(np.float64) - without.astype(np.float64)
        sigma = math.sqrt(float(record["noise_sigma"]) ** 2 + ROUNDING_VARIANCE)
        self.frames.append(
            DroneTrace(
                image=str(record["image"]),
                width=int(record["width"]),
                height=int(record["height"]),
                energy=float(np.sum(trace**2)),
                noise_sigma=sigma,
            )
        )

    def _frame(self, env: ChaseEnv, state: Mapping[str, Any], factor: int) -> np.ndarray:
        rng = np.random.default_rng()
        rng.bit_generator.state = state
        rgb, metres, sky, _, _ = render_scene(env, rng, factor)
        image, _ = camera_effects(rgb, metres, sky, rng, self.noise_free, factor)
        return image


def measure(data: Path | str, split: str = "test") -> list[DroneTrace]:
    """Every drone's trace in ``split`` of the dataset in ``data``, rendered again from
    the dataset's own config (a few minutes per thousand frames)."""
    root = Path(data)
    config_path = root / CONFIG_FILE
    if split not in SPLITS:
        raise CeilingError(f"split: {split!r} is not one of {', '.join(SPLITS)}")
    if not config_path.is_file():
        raise CeilingError(f"{config_path}: missing; the split cannot be rendered again")
    config = DatasetConfig.model_validate_json(config_path.read_text())
    count = config.counts()[split]
    if count == 0:
        raise CeilingError(f"{root}: the dataset has no {split} split")
    with tempfile.TemporaryDirectory(prefix="chaser-ceiling-") as scratch:
        counts = {name: count if name == split else 0 for name in SPLITS}
        again = config.model_copy(update={"out": Path(scratch), **counts})
        twins = _TwinRenderer(again)
        generate(again, observe=twins)
        for ours in sorted((Path(scratch) / "images" / split).iterdir()):
            theirs = root / "images" / split / ours.name
            if not theirs.is_file() or ours.read_bytes() != theirs.read_bytes():
                raise CeilingError(
                    f"{theirs}: rendered again, the frame differs from the file (another "
                    "PyBullet, OpenCV or numpy than the one that wrote it?)"
                )
    if not twins.frames:
        raise CeilingError(f"{root}: the {split} split has no frame with a drone")
    return twins.frames


@dataclass(slots=True)
class _TraceTally:
    """Drones, those found, and the ideal observer's expected finds, for one bucket."""

    drones: int = 0
    found: int = 0
    known: float = 0.0
    search: float = 0.0

    def add(self, frame: DroneTrace, found: bool) -> None:
        self.drones += 1
        self.found += found
        self.known += frame.known()
        self.search += frame.search()

    def result(self) -> dict[str, Any]:
        n = self.drones
        return {
            "drones": n,
            "detection_rate": self.found / n if n else None,
            "ceiling_known": self.known / n if n else None,
            "ceiling_search": self.search / n if n else None,
        }


def report(
    frames: Sequence[DroneTrace],
    data: Path | str,
    split: str,
    weights: Path | str,
    threshold: float | None = None,
) -> dict[str, Any]:
    """The ceilings over ``frames`` and the weights' detection rate beside them, overall
    and by d' bucket, each bucket also split into textured and plain scenery (where
    the misses of strong traces gather)."""
    dataset = YoloDataset(Path(data), split)
    detector = Detector(load_weights(weights))
    cutoff = detector.default_threshold if threshold is None else threshold
    index = {str(record["image"]): i for i, record in enumerate(dataset.records)}
    overall = _TraceTally()
    buckets = {name: _TraceTally() for name, _, _ in DPRIME_BUCKETS}
    scenery = {(name, kind): _TraceTally() for name, _, _ in DPRIME_BUCKETS for kind in SCENERY}
    for frame in frames:
        i = index[frame.image]
        candidates = detector.detect(dataset.image(i), 0.0)
        dets = [d for d in candidates if d.confidence >= cutoff]
        found = miss_kind(dataset.boxes(i), dets, candidates) == "found"
        bucket = bucket_of(frame.dprime, DPRIME_BUCKETS)
        assert bucket is not None  # the buckets cover 0..inf
        kind = SCENERY[0] if dataset.records[i].get("textured") else SCENERY[1]
        for tally in (overall, buckets[bucket], scenery[bucket, kind]):
            tally.add(frame, found)
    dprimes = np.array([f.dprime for f in frames])
    totals = overall.result()
    return {
        "split": split,
        "drones": totals["drones"],
        "false_alarm": MAX_FALSE_ALARM,
        "ceiling_known": totals["ceiling_known"],
        "ceiling_search": totals["ceiling_search"],
        "dprime_quantiles": {
            f"{q}%": round(float(np.percentile(dprimes, q)), 2) for q in (0, 1, 5, 10, 25, 50)
        },
        "weights": str(weights),
        "threshold": cutoff,
        "detection_rate": totals["detection_rate"],
        "by_dprime": {
            name: {
                **tally.result(),
                **{kind: scenery[name, kind].result() for kind in SCENERY},
            }
            for name, tally in buckets.items()
        },
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``chaser detector ceiling`` (and ``python -m detector_service.ceiling``)."""
    parser.add_argument("--data", type=Path, required=True, help="dataset folder")
    parser.add_argument("--split", default="test", help="train, val, test or calib")
    parser.add_argument(
        "--weights", type=Path, default=DEFAULT_WEIGHTS, help="default: the shipped weights"
    )
    parser.add_argument(
        "--threshold", type=float, default=None, help="confidence, 0-1 (default: the weights' own)"
    )
    parser.add_argument(
        "--frames-out", type=Path, default=None, help="also write each frame's d' here (JSONL)"
    )


def run(args: argparse.Namespace) -> int:
    if args.threshold is not None and not 0.0 <= args.threshold <= 1.0:
        problem = f"threshold: {args.threshold} is not in 0-1"
        print(f"chaser detector ceiling: {problem}", file=sys.stderr)
        return 2
    try:
        frames = measure(args.data, args.split)
        result = report(frames, args.data, args.split, args.weights, args.threshold)
    except (CeilingError, DetectorError) as exc:
        print(f"chaser detector ceiling: {exc}", file=sys.stderr)
        return 2
    if args.frames_out is not None:
        args.frames_out.parent.mkdir(parents=True, exist_ok=True)
        lines = (json.dumps({**asdict(f), "dprime": round(f.dprime, 3)}) for f in frames)
        args.frames_out.write_text("".join(line + "\n" for line in lines))
    print(json.dumps(result, indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m detector_service.ceiling", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
