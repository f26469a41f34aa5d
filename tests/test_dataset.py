"""The detector's dataset: YOLO layout, labels that round-trip, seeded and varied."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from detector_service.dataset import (
    CONFIG_FILE,
    DIGESTS_FILE,
    SPLITS,
    DatasetConfig,
    DatasetConfigError,
    _motion_kernel,
    generate,
    label_box,
    main,
    read_yolo_labels,
    split_digest,
    swept_box,
    yolo_line,
)
from shared_schemas.config import SpawnConfig

COUNTS = {"train": 14, "val": 4, "test": 4, "calib": 5}


def small_config(out: Path, seed: int = 3) -> DatasetConfig:
    return DatasetConfig(
        out=out,
        seed=seed,
        **COUNTS,
        resolutions=[(160, 120), (320, 240)],
        negative_fraction=0.3,
        fog_prob=0.5,
        night_prob=0.5,
        blur_prob=0.5,
        jpeg_prob=0.5,
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("ds")
    return out, generate(small_config(out))


def records(out: Path, split: str) -> list[dict[str, Any]]:
    lines = (out / "meta" / f"{split}.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def all_records(out: Path) -> list[dict[str, Any]]:
    return [r for split in SPLITS for r in records(out, split)]


def label_of(out: Path, record: dict[str, Any]) -> Path:
    image = Path(record["image"])
    return out / "labels" / image.parent.name / f"{image.stem}.txt"


def test_layout_and_data_yaml(dataset: tuple[Path, dict[str, Any]]) -> None:
    out, summary = dataset
    for split in SPLITS:
        images = sorted((out / "images" / split).glob("*.png"))
        labels = sorted((out / "labels" / split).glob("*.txt"))
        assert len(images) == len(labels) == COUNTS[split]
        assert [i.stem for i in images] == [lb.stem for lb in labels]
        assert len(records(out, split)) == COUNTS[split]
        assert summary["splits"][split]["images"] == COUNTS[split]
    text = (out / "data.yaml").read_text()
    assert f"path: {out.resolve()}" in text
    for split in SPLITS:
        assert f"{split}: images/{split}\n" in text
    assert "nc: 1\n" in text
    assert "names: ['drone']\n" in text
    # The config it was made with, read back whole (what the model card keeps).
    written = DatasetConfig.model_validate_json((out / CONFIG_FILE).read_text())
    assert written == small_config(out)
    digests = json.loads((out / DIGESTS_FILE).read_text())
    assert digests == summary["digests"]
    assert {split: d["frames"] for split, d in digests.items()} == COUNTS


def test_a_digest_changes_with_any_file_of_its_split(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    generate(small_config(out).model_copy(update={"train": 3, "val": 0, "test": 0, "calib": 0}))
    before = split_digest(out, "train")
    assert json.loads((out / DIGESTS_FILE).read_text()) == {"train": before}
    label = sorted((out / "labels" / "train").glob("*.txt"))[0]
    text = label.read_text()
    label.write_text(text + " ")
    assert split_digest(out, "train")["records_sha256"] != before["records_sha256"]
    label.write_text(text)
    image = sorted((out / "images" / "train").glob("*.png"))[-1]
    pixels = image.read_bytes()
    image.write_bytes(pixels[:-1])
    changed = split_digest(out, "train")
    assert changed["images_sha256"] != before["images_sha256"]
    assert changed["records_sha256"] == before["records_sha256"]
    image.write_bytes(pixels)
    renamed = image.with_name("x" + image.name)
    image.rename(renamed)  # the same bytes under another name
    assert split_digest(out, "train")["images_sha256"] != before["images_sha256"]
    renamed.rename(image)
    assert split_digest(out, "train") == before


def test_labels_round_trip_to_oracle_boxes(dataset: tuple[Path, dict[str, Any]]) -> None:
    out, _ = dataset
    positives = [r for r in all_records(out) if r["positive"]]
    assert positives
    for r in positives:
        (box,) = read_yolo_labels(label_of(out, r), r["width"], r["height"])
        for got, want in zip(box, r["box_px"], strict=True):
            assert abs(got - want) <= 1.0


def test_labels_are_the_drones_pixels_near_its_hull(
    dataset: tuple[Path, dict[str, Any]],
) -> None:
    """The label is the box of the intruder's rendered pixels: whole pixels, inside or
    within a pixel of the oracle's hull box (thin parts are not drawn at a distance)."""
    out, _ = dataset
    positives = [r for r in all_records(out) if r["positive"]]
    for r in positives:
        assert r["label"] == "pixels"
        box, hull = r["box_px"], r["hull_box_px"]
        assert all(float(v).is_integer() for v in box), box
        assert box[0] >= hull[0] - 1.0 and box[1] >= hull[1] - 1.0, (box, hull)
        assert box[2] <= hull[2] + 1.0 and box[3] <= hull[3] + 1.0, (box, hull)
    for r in all_records(out):
        if not r["positive"]:
            assert r["hull_box_px"] is None


def test_hull_labels_on_request(tmp_path: Path) -> None:
    config = small_config(tmp_path / "hull").model_copy(
        update={"label": "hull", "val": 0, "test": 0}
    )
    generate(config)
    positives = [r for r in records(config.out, "train") if r["positive"]]
    assert positives
    for r in positives:
        assert r["label"] == "hull" and r["box_px"] == r["hull_box_px"]


def test_yolo_line_round_trip_exactly(tmp_path: Path) -> None:
    box = (12.25, 30.5, 47.75, 61.0)
    line = yolo_line(box, 320, 240)
    assert line.startswith("0 ")
    (tmp_path / "x.txt").write_text(line + "\n\n")
    (back,) = read_yolo_labels(tmp_path / "x.txt", 320, 240)
    assert back == pytest.approx(box, abs=1e-3)


def test_negatives_empty_positives_one_normalised_line(
    dataset: tuple[Path, dict[str, Any]],
) -> None:
    out, _ = dataset
    rs = all_records(out)
    assert any(not r["positive"] for r in rs) and any(r["positive"] for r in rs)
    for r in rs:
        text = label_of(out, r).read_text()
        if not r["positive"]:
            assert text == ""
            assert r["negative_reason"] in ("removed", "out_of_view", "occluded")
            continue
        lines = text.splitlines()
        assert len(lines) == 1
        cls, *values = lines[0].split()
        assert cls == "0"
        assert all(0.0 <= float(v) <= 1.0 for v in values)
        assert r["distance_m"] > 0


def test_images_decode_at_recorded_resolution(dataset: tuple[Path, dict[str, Any]]) -> None:
    out, _ = dataset
    sizes = set()
    for r in all_records(out):
        image = cv2.imread(str(out / r["image"]), cv2.IMREAD_COLOR)
        assert image is not None
        assert image.shape == (r["height"], r["width"], 3)
        sizes.add((r["width"], r["height"]))
    assert sizes == {(160, 120), (320, 240)}


def test_conditions_vary(dataset: tuple[Path, dict[str, Any]]) -> None:
    out, _ = dataset
    rs = all_records(out)
    for flag in ("fog", "night", "blur"):
        assert {r[flag] for r in rs} == {True, False}, flag
    assert len({r["jpeg_quality"] is None for r in rs}) == 2
    assert len({tuple(r["ground_rgb"]) for r in rs}) > 3
    assert len({r["chaser_roll_deg"] for r in rs}) > 3
    distances = [r["distance_m"] for r in rs if r["positive"]]
    assert max(distances) - min(distances) > 3.0


def test_blur_is_an_angle_so_its_pixels_scale_with_the_width(
    dataset: tuple[Path, dict[str, Any]],
) -> None:
    out, _ = dataset
    defaults = DatasetConfig()
    lo, hi = defaults.blur_deg
    blurred = [r for r in all_records(out) if r["blur"]]
    assert blurred
    for r in blurred:
        degrees = r["blur_px"] / r["width"] * defaults.hfov_deg
        assert lo - 0.01 <= degrees <= hi + 0.01, r


@pytest.mark.parametrize(("length", "angle"), [(0.7, 0.0), (1.4, 30.0), (5.6, 30.0), (9.2, 135.0)])
def test_motion_kernel_is_a_centred_streak_of_that_length(length: float, angle: float) -> None:
    kernel = _motion_kernel(length, angle)
    assert kernel.shape[0] == kernel.shape[1] and kernel.shape[0] % 2 == 1
    assert kernel.sum() == pytest.approx(1.0)
    c = (kernel.shape[0] - 1) / 2.0
    ys, xs = np.mgrid[: kernel.shape[0], : kernel.shape[1]]
    # the centroid stays on the centre pixel, so the blur does not move the label's centre
    assert (kernel * xs).sum() == pytest.approx(c, abs=1e-5)
    assert (kernel * ys).sum() == pytest.approx(c, abs=1e-5)
    # spread along the streak: a uniform segment of length L has variance L^2 / 12 (plus
    # the bilinear splat's own, at most 1/4 px^2); across it only the splat's
    ux, uy = np.cos(np.radians(angle)), np.sin(np.radians(angle))
    along = ((xs - c) * ux + (ys - c) * uy) ** 2
    across = ((xs - c) * -uy + (ys - c) * ux) ** 2
    assert length**2 / 12 - 0.02 <= (kernel * along).sum() <= length**2 / 12 + 0.25
    assert (kernel * across).sum() <= 0.25


@pytest.mark.parametrize(
    ("angle", "want"),
    [
        (0.0, (8.0, 10.0, 15.0, 12.0)),
        (90.0, (10.0, 8.0, 13.0, 14.0)),
        (135.0, (8.586, 8.586, 14.414, 13.414)),
    ],
)
def test_swept_box_is_the_box_smeared_half_the_streak_either_way(
    angle: float, want: tuple[float, float, float, float]
) -> None:
    assert swept_box((10.0, 10.0, 13.0, 12.0), 4.0, angle, 160, 120) == pytest.approx(
        want, abs=1e-3
    )
    # clipped to the image (unclipped, as above, the centre stays where it was)
    assert swept_box((0.5, 1.0, 4.0, 3.0), 4.0, 0.0, 5, 120) == (0.0, 1.0, 5.0, 3.0)


@pytest.mark.parametrize(("length", "angle"), [(2.8, 20.0), (5.6, 100.0), (9.2, 160.0)])
def test_swept_box_is_where_the_kernel_smears_a_drone(length: float, angle: float) -> None:
    """The label's geometry and the image's blur agree: blurring a drone's mask with the
    dataset's own kernel covers the swept box, to the bilinear splat's pixel."""
    mask = np.zeros((60, 80), np.float32)
    mask[25:29, 30:36] = 1.0  # the box (30, 25, 36, 29) in pixel edges
    smeared = cv2.filter2D(mask, -1, _motion_kernel(length, angle))
    ys, xs = np.nonzero(smeared > 1e-3)
    support = (xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0)
    swept = swept_box((30.0, 25.0, 36.0, 29.0), length, angle, 80, 60)
    assert swept == pytest.approx(support, abs=1.0)
    assert swept[2] - swept[0] > 6.0 and swept[3] - swept[1] > 4.0


def test_swept_blur_labels_change_only_the_blurred_frames_labels(
    dataset: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    out, _ = dataset
    swept = tmp_path / "swept"
    generate(small_config(swept).model_copy(update={"blur_label": "swept"}))
    blurred = 0
    for r in all_records(swept):
        (twin,) = [
            t for t in records(out, Path(r["image"]).parent.name) if t["image"] == r["image"]
        ]
        assert (swept / r["image"]).read_bytes() == (out / r["image"]).read_bytes()
        assert r["sharp_box_px"] == twin["box_px"] and r["blur_label"] == "swept"
        text = label_of(swept, r).read_text()
        if not (r["positive"] and r["blur"]):
            assert text == label_of(out, twin).read_text()
            continue
        blurred += 1
        (box,) = read_yolo_labels(label_of(swept, r), r["width"], r["height"])
        x0, y0, x1, y1 = r["sharp_box_px"]
        assert box[0] <= x0 + 1e-3 and box[1] <= y0 + 1e-3, (box, r["sharp_box_px"])
        assert box[2] >= x1 - 1e-3 and box[3] >= y1 - 1e-3, (box, r["sharp_box_px"])
        assert (box[2] - box[0]) * (box[3] - box[1]) > (x1 - x0) * (y1 - y0)
        # the label follows from the sharp twin's meta alone: old data can be relabelled
        relabelled = label_box(twin, "swept")
        assert relabelled is not None
        assert yolo_line(relabelled, r["width"], r["height"]) + "\n" == text
        assert label_box(twin, "sharp") == pytest.approx(twin["box_px"])
    assert blurred > 0


def test_same_seed_same_labels_and_meta(
    dataset: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    out, summary = dataset
    again = tmp_path / "again"
    assert generate(small_config(again))["digests"] == summary["digests"]
    for split in SPLITS:
        meta = f"meta/{split}.jsonl"
        assert (again / meta).read_bytes() == (out / meta).read_bytes()
        for label in (out / "labels" / split).glob("*.txt"):
            assert (again / "labels" / split / label.name).read_bytes() == label.read_bytes()


def test_different_seed_differs(dataset: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    out, _ = dataset
    other = tmp_path / "other"
    generate(small_config(other, seed=4).model_copy(update={"val": 0, "test": 0}))
    assert records(other, "train") != records(out, "train")


def test_splits_use_distinct_episodes(dataset: tuple[Path, dict[str, Any]]) -> None:
    out, _ = dataset
    seeds = {split: {r["episode_seed"] for r in records(out, split)} for split in SPLITS}
    assert not seeds["train"] & seeds["test"]
    assert not seeds["train"] & seeds["val"]
    assert not seeds["calib"] & (seeds["train"] | seeds["val"] | seeds["test"])


# The records of `dataset`, pinned. Every frame follows from the seed through the
# scenes, the physics and the renderer's mask, so a change here means `make detector`
# would no longer draw the data the model card was measured on (rendered again by this
# generator, its calibration split came out byte-equal and its test split scores the
# card exactly): either a bug, or new data, weights and card, and this digest with them.
META_SHA256 = "4f70656eccd184edcbf041c00d61441d556dbd04a85f513e2f4ad10685217b32"


def test_the_generator_still_draws_the_same_frames(dataset: tuple[Path, dict[str, Any]]) -> None:
    out, _ = dataset
    digest = hashlib.sha256()
    for split in SPLITS:
        digest.update((out / "meta" / f"{split}.jsonl").read_bytes())
    assert digest.hexdigest() == META_SHA256


def test_calibration_split_holds_only_empty_frames(dataset: tuple[Path, dict[str, Any]]) -> None:
    out, summary = dataset
    calib = records(out, "calib")
    assert summary["splits"]["calib"] == {"images": 5, "negatives": 5}
    assert len(calib) == 5 and not any(r["positive"] for r in calib)
    assert {r["negative_reason"] for r in calib} <= {"removed", "occluded", "out_of_view"}
    for r in calib:
        assert label_of(out, r).read_text() == ""


def test_only_adds_a_split_as_a_whole_run_writes_it(
    dataset: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    """A calibration split added to an existing dataset is the one a whole run writes,
    and the splits already there are untouched."""
    out, _ = dataset
    later = tmp_path / "later"
    generate(small_config(later).model_copy(update={"calib": 0}))
    kept = ("data.yaml", CONFIG_FILE, DIGESTS_FILE, "calib.jsonl")
    others = [f for f in later.rglob("*") if f.is_file() and "calib" not in f.parts[-2]]
    others = [f for f in others if f.name not in kept]
    before = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in others}
    assert len(before) > 40  # the images, labels and meta of train, val and test
    # The other splits' counts are the dataset's own, whatever the call says.
    asked = small_config(later).model_copy(update={"train": 99, "val": 0})
    summary = generate(asked, only=["calib", "calib"])
    assert list(summary["splits"]) == ["calib"]
    for split in SPLITS:
        meta = f"meta/{split}.jsonl"
        assert (later / meta).read_bytes() == (out / meta).read_bytes()
    for image in (out / "images" / "calib").glob("*.png"):
        assert (later / "images" / "calib" / image.name).read_bytes() == image.read_bytes()
    assert {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in others} == before
    written = DatasetConfig.model_validate_json((later / CONFIG_FILE).read_text())
    assert written == small_config(later)
    whole = json.loads((out / DIGESTS_FILE).read_text())
    assert summary["digests"] == json.loads((later / DIGESTS_FILE).read_text()) == whole
    # Written again with fewer frames, the split holds those alone.
    generate(small_config(later).model_copy(update={"calib": 2}), only=["calib"])
    assert len(list((later / "images" / "calib").glob("*.png"))) == 2
    assert len(list((later / "labels" / "calib").glob("*.txt"))) == 2
    assert len(records(later, "calib")) == 2


def test_an_interrupted_split_leaves_the_old_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import detector_service.dataset as dataset_module

    out = tmp_path / "ds"
    config = small_config(out).model_copy(update={"train": 0, "val": 0, "test": 0, "calib": 3})
    generate(config)
    files = sorted(f for f in out.rglob("*") if f.is_file())
    before = {f: f.read_bytes() for f in files}
    real, calls = dataset_module.camera_effects, []

    def failing(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the run stopped halfway
        return real(*args, **kwargs)

    monkeypatch.setattr(dataset_module, "camera_effects", failing)
    with pytest.raises(KeyboardInterrupt):
        generate(config.model_copy(update={"calib": 5}), only=["calib"])
    monkeypatch.setattr(dataset_module, "camera_effects", real)
    assert (out / "images" / "calib.partial").is_dir()  # what it had written, set aside
    assert {f: f.read_bytes() for f in files} == before  # the old split and config whole
    generate(config.model_copy(update={"calib": 5}), only=["calib"])
    assert len(records(out, "calib")) == 5
    assert not list(out.rglob("*.partial"))


def test_the_recorded_config_says_what_is_on_disk_after_an_interruption(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Stopped in its second split, an --only run has recorded the first split's new
    count and the second's old one; a whole run stopped halfway records no config."""
    import detector_service.dataset as dataset_module

    out = tmp_path / "ds"
    config = small_config(out).model_copy(update={"train": 0, "val": 2, "test": 0, "calib": 2})
    generate(config)
    real, calls = dataset_module.camera_effects, []

    def failing(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        if len(calls) == 5:  # the first frame of the second split
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(dataset_module, "camera_effects", failing)
    with pytest.raises(KeyboardInterrupt):
        generate(config.model_copy(update={"val": 4, "calib": 3}), only=["val", "calib"])
    recorded = DatasetConfig.model_validate_json((out / CONFIG_FILE).read_text())
    assert (recorded.val, recorded.calib) == (4, 2)
    assert (len(records(out, "val")), len(records(out, "calib"))) == (4, 2)
    recorded_digests = json.loads((out / DIGESTS_FILE).read_text())
    assert {split: d["frames"] for split, d in recorded_digests.items()} == {"val": 4, "calib": 2}
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        generate(config.model_copy(update={"val": 4, "calib": 3}))
    assert not (out / CONFIG_FILE).exists()
    assert not (out / DIGESTS_FILE).exists()
    with pytest.raises(DatasetConfigError, match="missing"):
        generate(config, only=["calib"])


def test_only_refuses_a_dataset_of_other_options(
    dataset: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = dataset
    other = small_config(out).model_copy(update={"fog_prob": 0.1, "night_prob": 0.2})
    with pytest.raises(DatasetConfigError, match="other fog_prob, night_prob;"):
        generate(other, only=["calib"])
    with pytest.raises(DatasetConfigError, match="unknown split"):
        generate(small_config(out), only=["holdout"])
    with pytest.raises(DatasetConfigError, match="no split named"):
        generate(small_config(out), only=[])
    assert main(["--out", str(out), "--only", " "]) == 2  # --only "": not every split
    with pytest.raises(DatasetConfigError, match="missing"):
        generate(small_config(tmp_path / "none"), only=["calib"])
    argv = ["--out", str(tmp_path / "none"), "--calib", "2", "--only", "calib"]
    assert main(argv) == 2
    assert "only adds splits to an existing dataset" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


def test_textures_change_the_images_and_nothing_else(tmp_path: Path) -> None:
    # Textures draw from each episode's own seed: the same episodes with them or without.
    outs = {}
    for prob in (0.0, 1.0):
        out = outs[prob] = tmp_path / f"textures{prob}"
        base = small_config(out).model_copy(update={"train": 0, "test": 0, "calib": 0, "val": 8})
        generate(base.model_copy(update={"texture_prob": prob}))
    plain, textured = records(outs[0.0], "val"), records(outs[1.0], "val")
    assert [r["textured"] for r in plain] == [False] * 8
    assert [r["textured"] for r in textured] == [True] * 8
    assert all(r["texture_tile_m"] > 0 for r in textured)
    drop = {"textured", "texture_ground", "texture_tile_m", "texture_facades"}
    assert [{k: v for k, v in r.items() if k not in drop} for r in textured] == [
        {k: v for k, v in r.items() if k not in drop} for r in plain
    ]
    for r in plain:
        assert label_of(outs[0.0], r).read_text() == label_of(outs[1.0], r).read_text()
    changed = sum(
        not np.array_equal(
            cv2.imread(str(outs[0.0] / r["image"])), cv2.imread(str(outs[1.0] / r["image"]))
        )
        for r in plain
    )
    assert changed == 8


def test_bad_ranges_refused() -> None:
    with pytest.raises(ValidationError):
        DatasetConfig(distance_m=(30.0, 10.0))
    with pytest.raises(ValidationError):
        DatasetConfig(resolutions=[(8, 8)])
    with pytest.raises(ValidationError):
        DatasetConfig(negative_fraction=1.5)
    with pytest.raises(ValidationError):
        DatasetConfig(blur_deg=(1.0, 0.5))
    with pytest.raises(ValidationError, match="texture_prob"):
        DatasetConfig(texture_prob=1.5)


def test_main_entry_point(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    argv = ["--out", str(out), "--train", "2", "--val", "1", "--test", "1", "--seed", "5"]
    assert main([*argv, "--resolutions", "160x120"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["splits"]["train"]["images"] == 2
    assert len(list((out / "images" / "test").glob("*.png"))) == 1


def test_chaser_command_writes_the_same_dataset(tmp_path: Path) -> None:
    from chaser.cli import main as chaser_main

    out = tmp_path / "ds"
    argv = ["detector", "dataset", "--out", str(out), "--train", "2", "--val", "1"]
    assert chaser_main([*argv, "--test", "1", "--resolutions", "320x240"]) == 0
    assert (out / "data.yaml").exists()
    assert len(list((out / "labels" / "train").glob("*.txt"))) == 2


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--supersample", "5"], "supersample"),
        (["--negative-fraction", "3"], "negative_fraction"),
        (["--resolutions", "320x"], "'320x' is not WIDTHxHEIGHT"),
    ],
)
def test_bad_options_are_refused_by_name(
    flags: list[str], named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--out", str(tmp_path / "ds"), *flags]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


def test_supersampled_frames_are_the_mean_of_the_finer_render(tmp_path: Path) -> None:
    """With the camera's own effects off, a supersampled frame is the render averaged
    over each pixel's k x k samples, and the sky lies under it at the finer size."""
    import detector_service.dataset as dataset_module

    neutral = {
        "fog_prob": 0.0,
        "night_prob": 0.0,
        "blur_prob": 0.0,
        "jpeg_prob": 0.0,
        "noise_sigma": (0.0, 0.0),
        "gain": (1.0, 1.0),
        "contrast": (1.0, 1.0),
        "gamma": (1.0, 1.0),
    }
    config = small_config(tmp_path).model_copy(update={**neutral, "supersample": 2})
    fine = np.random.default_rng(0).integers(0, 256, (24, 32, 3)).astype(np.uint8)
    fine[:6] = 0  # the top rows are sky: the sky's gradient replaces them
    sky = np.zeros((24, 32), dtype=bool)
    sky[:6] = True
    out, _ = dataset_module.camera_effects(
        fine, np.ones((24, 32)), sky, np.random.default_rng(1), config, supersample=2
    )
    assert out.shape == (12, 16, 3)
    mean = fine[6:].reshape(9, 2, 16, 2, 3).astype(float).mean(axis=(1, 3))
    assert np.abs(out[3:].astype(float) - mean).max() <= 0.5  # rounded to grey levels
    assert out[:3].min() > 0  # sky, not the render's black


def test_supersampled_labels_fall_on_the_finer_grid(tmp_path: Path) -> None:
    config = small_config(tmp_path / "ss").model_copy(
        update={"train": 8, "val": 0, "test": 0, "calib": 0, "supersample": 2}
    )
    generate(config)
    boxes = [r["box_px"] for r in records(tmp_path / "ss", "train") if r["positive"]]
    assert boxes
    for record in records(tmp_path / "ss", "train"):
        image = cv2.imread(str(tmp_path / "ss" / record["image"]))
        assert image.shape[:2] == (record["height"], record["width"])
    edges = np.array(boxes).ravel()
    assert np.allclose(edges * 2, np.rint(edges * 2))  # halves of a pixel
    assert not np.allclose(edges, np.rint(edges))  # and not always whole ones


def test_a_share_of_supersampled_episodes_keeps_the_episodes(tmp_path: Path) -> None:
    """Whether an episode is supersampled draws from the episode's own stream: at a share
    of 0 the frames are those of one sample a pixel, and at a half both kinds come."""
    base = small_config(tmp_path).model_copy(
        update={"train": 12, "val": 0, "test": 0, "calib": 0, "negative_fraction": 0.0}
    )
    outs = {}
    for name, update in {
        "one": {},
        "none": {"supersample": 2, "supersample_prob": 0.0},
        "half": {"supersample": 2, "supersample_prob": 0.5},
    }.items():
        outs[name] = tmp_path / name
        generate(base.model_copy(update={**update, "out": outs[name]}))
    one, none, half = (records(outs[n], "train") for n in ("one", "none", "half"))
    assert [r["supersample"] for r in none] == [1] * 12
    assert [{k: v for k, v in r.items() if k != "supersample"} for r in none] == one
    for image in (outs["one"] / "images" / "train").glob("*.png"):
        assert (outs["none"] / "images" / "train" / image.name).read_bytes() == image.read_bytes()
    factors = {r["episode_seed"]: r["supersample"] for r in half}
    assert set(factors.values()) == {1, 2}
    for r in half:  # one sample a pixel: whole-pixel labels
        if r["supersample"] == 1 and r["box_px"] is not None:
            assert r["box_px"] == [float(round(v)) for v in r["box_px"]]


def test_episodes_below_the_chaser_show_the_drone_low_in_the_frame(tmp_path: Path) -> None:
    """``below_prob`` spawns the intruder 5-25 deg under the chaser, where sinusoidal and
    random chases hold it: seen against the near ground, below the image's middle."""
    base = small_config(tmp_path).model_copy(
        update={"train": 24, "val": 0, "test": 0, "calib": 0, "negative_fraction": 0.0}
    )
    centres = {}
    for prob in (0.0, 1.0):
        out = tmp_path / f"below{prob}"
        generate(base.model_copy(update={"out": out, "below_prob": prob}))
        rs = records(out, "train")
        assert [r.get("below", False) for r in rs] == [bool(prob)] * 24
        centres[prob] = np.mean([(r["box_px"][1] + r["box_px"][3]) / 2 / r["height"] for r in rs])
    assert centres[0.0] == pytest.approx(0.55, abs=0.1)
    assert centres[1.0] > centres[0.0] + 0.06  # 0.09 measured


def test_no_episode_below_the_chaser_keeps_the_frames_of_before(tmp_path: Path) -> None:
    """At ``below_prob`` 0 (the default) the records carry no ``below`` field, so the
    meta digest above still holds; at a half both kinds of episode come."""
    out = tmp_path / "half"
    generate(small_config(out).model_copy(update={"below_prob": 0.5}))
    assert {r["below"] for r in all_records(out)} == {True, False}
    with pytest.raises(ValidationError, match="below_elevation_deg"):
        DatasetConfig(below_elevation_deg=(-5.0, -25.0))


def test_level_episodes_spawn_where_the_env_spawns() -> None:
    """The data's level episodes take the env's own spawn elevations, so a change to the
    env's default reaches the data instead of leaving a second copy behind."""
    spawn = SpawnConfig()
    assert DatasetConfig().elevation_deg == (spawn.min_elevation_deg, spawn.max_elevation_deg)
