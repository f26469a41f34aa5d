"""The drone's trace in a frame, rendered again without it: the d' of each drone, the
ceiling it sets on any detector, and the shipped weights' rate beside it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from detector_service.ceiling import (
    DPRIME_BUCKETS,
    SCENERY,
    CeilingError,
    detection_probability,
    main,
    measure,
    report,
)
from detector_service.dataset import DatasetConfig, generate
from detector_service.settings import DEFAULT_WEIGHTS

FRAMES = 10


def tiny_config(out: Path, **changes: Any) -> DatasetConfig:
    """A test split of ``FRAMES`` frames at 160x120, no calibration or training frames."""
    counts = {"train": 0, "val": 0, "test": FRAMES, "calib": 0}
    fields = {"out": out, "seed": 7, "resolutions": [(160, 120)], **counts, **changes}
    return DatasetConfig.model_validate(fields)


def positives(out: Path) -> list[dict[str, Any]]:
    lines = (out / "meta" / "test.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["positive"]]


@pytest.fixture(scope="module")
def textured(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Textures in every episode, and JPEG, fog, night and blur in half the frames: every
    stream the generator draws from between two frames."""
    out = tmp_path_factory.mktemp("ceiling") / "data"
    odds = {"fog_prob": 0.5, "night_prob": 0.5, "blur_prob": 0.5, "jpeg_prob": 0.5}
    generate(tiny_config(out, texture_prob=1.0, **odds))
    return out


def test_every_drone_is_measured_and_the_split_renders_again_unchanged(textured: Path) -> None:
    # measure() compares every frame it renders again with the file, byte for byte: were
    # the twin without the drone to leave the episode other than it found it (the
    # drone's pose, its velocity, the stream), the frames after the first would differ.
    frames = measure(textured)
    assert [f.image for f in frames] == [r["image"] for r in positives(textured)]
    assert len(frames) >= FRAMES // 2
    assert all(f.energy > 0.0 and f.dprime > 0.0 for f in frames)
    noise = {r["image"]: r["noise_sigma"] for r in positives(textured)}
    for f in frames:  # the rounding's 1/12 grey level squared under the sensor's noise
        assert f.noise_sigma == pytest.approx(math.hypot(noise[f.image], math.sqrt(1 / 12)))


def test_supersampled_frames_render_again_unchanged(tmp_path: Path) -> None:
    # Rendered at twice the size and averaged down: the twins are drawn at that size too.
    out = tmp_path / "data"
    generate(tiny_config(out, texture_prob=0.0, supersample=2, supersample_prob=1.0))
    assert {r["supersample"] for r in positives(out)} == {2}
    frames = measure(out)
    assert len(frames) == len(positives(out)) and all(f.dprime > 0.0 for f in frames)


def test_a_frame_that_is_not_what_the_seed_renders_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "data"
    generate(tiny_config(out, texture_prob=0.0))
    first = out / positives(out)[0]["image"]
    first.write_bytes(first.read_bytes()[:-1] + b"\x00")
    with pytest.raises(CeilingError, match=first.name):
        measure(out)


def test_a_darker_exposure_leaves_a_weaker_trace(tmp_path: Path) -> None:
    # The same episodes and frames (every range draws its numbers whatever its odds),
    # by day at gain 1 and at night at gain 0.15: the drone's light, and so its trace,
    # scales with the exposure; the noise stays.
    day, night = tmp_path / "day", tmp_path / "night"
    fixed = {"texture_prob": 0.0, "fog_prob": 0.0, "blur_prob": 0.0, "jpeg_prob": 0.0}
    generate(tiny_config(day, night_prob=0.0, gain=(1.0, 1.0), **fixed))
    generate(tiny_config(night, night_prob=1.0, night_gain=(0.15, 0.15), **fixed))
    by_day, at_night = measure(day), measure(night)
    assert [f.image for f in by_day] == [f.image for f in at_night]
    ratios = np.array([n.dprime / d.dprime for d, n in zip(by_day, at_night, strict=True)])
    # 0.15 times the light, tinted (0.8, 0.9, 1.1) and rounded to whole grey levels
    assert np.all(ratios < 0.3) and np.median(ratios) > 0.05


def test_the_ideal_observer_at_a_known_place_and_searching() -> None:
    # At d' = 0 it boxes an empty frame as often as a full one: the false-alarm rate.
    assert detection_probability(0.0, 1, 0.05) == pytest.approx(0.05)
    # 1.645 sd is the one-sided 5 % point: half the drones there are found.
    assert detection_probability(1.6449, 1, 0.05) == pytest.approx(0.5, abs=1e-4)
    # Searching more places at the same false-alarm rate needs a higher threshold.
    assert detection_probability(3.0, 1200, 0.05) < detection_probability(3.0, 1, 0.05)
    assert detection_probability(8.0, 19_200, 0.05) > 0.999
    with pytest.raises(ValueError, match="places"):
        detection_probability(1.0, 0, 0.05)


def test_report_scores_the_weights_beside_the_ceiling(textured: Path) -> None:
    frames = measure(textured)
    result = report(frames, textured, "test", DEFAULT_WEIGHTS)
    assert result["drones"] == len(frames)
    assert 0.0 <= result["detection_rate"] <= 1.0
    assert result["ceiling_search"] <= result["ceiling_known"] <= 1.0
    buckets = result["by_dprime"]
    assert list(buckets) == [name for name, _, _ in DPRIME_BUCKETS]
    assert sum(b["drones"] for b in buckets.values()) == len(frames)
    for bucket in buckets.values():  # every episode here is textured
        assert bucket[SCENERY[0]]["drones"] == bucket["drones"]
        assert bucket[SCENERY[1]]["drones"] == 0


def test_the_command_names_what_is_wrong(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--data", str(tmp_path)]) == 2
    assert "dataset.json: missing" in capsys.readouterr().err
    assert main(["--data", str(tmp_path), "--threshold", "1.5"]) == 2
    assert "threshold" in capsys.readouterr().err
    out = tmp_path / "data"
    generate(tiny_config(out, texture_prob=0.0))
    assert main(["--data", str(out), "--split", "calib"]) == 2
    assert "no calib split" in capsys.readouterr().err
    assert main(["--data", str(out), "--split", "nope"]) == 2
    assert "split: 'nope'" in capsys.readouterr().err


def test_the_command_prints_the_report_and_writes_each_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "data"
    generate(tiny_config(out, texture_prob=0.0))
    per_frame = tmp_path / "frames.jsonl"
    assert main(["--data", str(out), "--frames-out", str(per_frame)]) == 0
    printed = json.loads(capsys.readouterr().out)
    lines = [json.loads(line) for line in per_frame.read_text().splitlines()]
    assert printed["drones"] == len(lines) == len(positives(out))
    for line in lines:
        dprime = math.sqrt(line["energy"]) / line["noise_sigma"]
        assert line["dprime"] == pytest.approx(dprime, abs=1e-3)
