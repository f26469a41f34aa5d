"""The detector model, its targets and loss, save/load, and a tiny train + evaluate."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from detector_service import model as model_module
from detector_service.card import (
    CardError,
    SweepRow,
    choose_threshold,
    oracle_noise,
    set_threshold,
    threshold_split,
    threshold_sweep,
)
from detector_service.cpu import native_bf16, resolve_precision, training_precision
from detector_service.data import DatasetError, YoloDataset, read_meta
from detector_service.dataset import DatasetConfig, generate
from detector_service.evaluation import MISS_KINDS, box_contrast, evaluate, miss_kind
from detector_service.evaluation import main as evaluate_main
from detector_service.loss import detection_loss, make_targets
from detector_service.model import (
    CenterNet,
    Detection,
    Detector,
    DetectorConfig,
    DetectorError,
    ImageError,
    WeightsError,
    count_parameters,
    decode,
    fold_batchnorm,
    load_weights,
    save_weights,
    weights_extra,
)
from detector_service.settings import DEFAULT_WEIGHTS
from detector_service.train import TrainDetectorConfig, _seed_worker, train
from detector_service.train import main as train_main
from shared_schemas.config import OracleNoise
from shared_schemas.detector import Runtime


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("det") / "data"
    generate(
        DatasetConfig(
            out=out,
            train=8,
            val=2,
            test=4,
            calib=3,
            resolutions=[(320, 240)],
            negative_fraction=0.0,
        )
    )
    return out


def test_decode_hand_made_heatmap() -> None:
    out = torch.zeros(1, 5, 30, 40)
    out[0, 0] = -10.0
    out[0, 0, 10, 20] = 5.0  # a peak at cell (x 20, y 10)
    out[0, 0, 10, 21] = 2.0  # a neighbour: suppressed by the local-max NMS
    out[0, 1, 10, 20] = math.log(12.0)
    out[0, 2, 10, 20] = math.log(6.0)
    out[0, 3, 10, 20] = 0.25
    out[0, 4, 10, 20] = 0.75
    (dets,) = decode(out, threshold=0.5, top_k=5, stride=4)
    assert len(dets) == 1
    d = dets[0]
    cx, cy = (20 + 0.25) * 4, (10 + 0.75) * 4
    assert d.box() == pytest.approx((cx - 6, cy - 3, cx + 6, cy + 3), abs=1e-4)
    assert d.confidence == pytest.approx(1 / (1 + math.exp(-5.0)), abs=1e-6)
    assert decode(out, threshold=0.999, top_k=5) == [[]]
    corner = torch.zeros(2, 5, 2, 2)  # fewer cells than top_k: every cell, flat, a peak
    assert [len(d) for d in decode(corner, threshold=0.5, top_k=10)] == [4, 4]
    out[0, 0, 10, 20] = math.nan  # broken weights: no box with a NaN confidence,
    out[0, 0, 5, 5] = 3.0  # and the boxes after it in the ranking are kept
    (dets,) = decode(out, threshold=0.5, top_k=5)
    assert [d.confidence for d in dets] == pytest.approx([1 / (1 + math.exp(-3.0))])


@pytest.mark.parametrize("stride", [4, 2])
@pytest.mark.parametrize(("height", "width"), [(240, 320), (120, 160)])
def test_output_shapes(height: int, width: int, stride: int) -> None:
    model = CenterNet(DetectorConfig(stride=stride)).eval()
    x = torch.randint(0, 256, (2, 3, height, width), dtype=torch.uint8)
    with torch.no_grad():
        out = model(x)
    assert out.shape == (2, 5, height // stride, width // stride)
    assert count_parameters(model) < 400_000
    assert (model.lat2 is not None) == (stride == 2)


@pytest.mark.parametrize("stride", [4, 2])
def test_outputs_that_are_the_targets_decode_to_the_labels(stride: int) -> None:
    """Targets and decoding agree at either output stride: the heatmap's peaks with
    the size and offset at those cells come back as the very boxes they were made of."""
    boxes = [(41.0, 21.0, 44.0, 23.0), (100.5, 60.0, 131.0, 77.5)]  # 3x2 px and 30x17
    t = make_targets(boxes, 160, 120, stride, regress_area="neighbourhood", min_radius=1)
    heat = t["heatmap"]
    assert heat.shape == (1, 120 // stride, 160 // stride)
    logits = torch.where(heat.eq(1.0), 10.0, torch.logit(heat.clamp(1e-4, 0.9), eps=1e-4))
    outputs = torch.cat([logits, t["size"], t["offset"]])[None]
    (dets,) = decode(outputs, threshold=0.5, top_k=5, stride=stride)
    found = sorted(d.box() for d in dets)
    assert len(found) == 2
    for got, want in zip(found, sorted(boxes), strict=True):
        assert got == pytest.approx(want, abs=1e-4)


def test_save_load_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = CenterNet(DetectorConfig(threshold=0.2)).eval()
    path = tmp_path / "w.pt"
    save_weights(path, model)
    loaded = load_weights(path)
    assert loaded.config == model.config
    x = torch.randint(0, 256, (1, 3, 120, 160), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(model(x), loaded(x))
    assert path.stat().st_size < 2_000_000
    (tmp_path / "bad.pt").write_bytes(b"not a weights file")
    with pytest.raises(WeightsError):
        load_weights(tmp_path / "bad.pt")
    with pytest.raises(WeightsError):
        load_weights(tmp_path / "missing.pt")


def test_detector_rejects_bad_images() -> None:
    detector = Detector(CenterNet())
    with pytest.raises(ImageError):
        detector.detect(np.zeros((120, 160), dtype=np.uint8))
    assert isinstance(detector.detect(np.zeros((120, 160, 3), dtype=np.uint8)), list)


def test_targets_peak_size_offset() -> None:
    box = (41.0, 21.0, 61.0, 31.0)  # centre (51, 26) → cell (12, 6), offset (0.75, 0.5)
    t = make_targets([box], width=160, height=120, stride=4)
    heat = t["heatmap"][0]
    assert heat.shape == (30, 40)
    assert heat.max() == 1.0
    iy, ix = divmod(int(heat.argmax()), 40)
    assert (ix, iy) == (12, 6)
    assert float(t["mask"].sum()) == 1.0
    assert t["size"][:, 6, 12].tolist() == pytest.approx([math.log(20.0), math.log(10.0)])
    assert t["offset"][:, 6, 12].tolist() == pytest.approx([0.75, 0.5])
    assert 0.0 < float(heat[6, 13]) < 1.0  # a Gaussian around the peak
    empty = make_targets([], width=160, height=120)
    assert float(empty["heatmap"].sum()) == 0.0


def test_neighbourhood_targets_decode_the_same_box_from_every_trained_cell() -> None:
    box = (41.0, 21.0, 46.0, 23.0)  # 5x2 px: a far drone, one cell of Gaussian alone
    stride = 4
    centre = make_targets([box], width=160, height=120, stride=stride)
    assert int((centre["mask"] > 0).sum()) == 1
    assert int((centre["heatmap"] > 1e-3).sum()) == 1  # radius 0: neighbours are negatives
    t = make_targets([box], 160, 120, stride, regress_area="neighbourhood", min_radius=1)
    weights = t["mask"][0]
    cells = torch.nonzero(weights > 0).tolist()
    assert len(cells) == 9  # the 3x3 block around cell (10, 5)
    assert float(weights[5, 10]) == 1.0 and float(weights[5, 11]) < 1.0
    for iy, ix in cells:
        cx = (ix + float(t["offset"][0, iy, ix])) * stride
        cy = (iy + float(t["offset"][1, iy, ix])) * stride
        w, h = (math.exp(float(v)) for v in t["size"][:, iy, ix])
        assert (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2) == pytest.approx(box)
    heat = t["heatmap"][0]
    assert 0.0 < float(heat[5, 11]) < 0.5  # min_radius: a soft neighbour, not a negative


def test_negative_weight_scales_only_the_background_term() -> None:
    targets = make_targets([(41.0, 21.0, 61.0, 31.0)], width=160, height=120)
    batch = {k: v[None] for k, v in targets.items()}
    outputs = torch.zeros(1, 5, 30, 40)
    outputs[:, 0] = -2.0  # a warm background everywhere...
    outputs[0, 0, 6, 12] = 3.0  # ...and a confident peak at the box's centre cell
    plain = detection_loss(outputs, batch)
    heavy = detection_loss(outputs, batch, negative_weight=3.0)
    peak_only = outputs.clone()
    peak_only[:, 0] = -20.0  # no background at all: the background term is ~0
    peak_only[0, 0, 6, 12] = 3.0
    positive = float(detection_loss(peak_only, batch)["heatmap"])
    background = float(plain["heatmap"]) - positive
    assert background > 0.1
    assert float(heavy["heatmap"]) == pytest.approx(positive + 3.0 * background, rel=1e-4)
    assert float(heavy["size"]) == float(plain["size"])


def test_dataset_flip_mirrors_boxes(tiny_dataset: Path) -> None:
    plain = YoloDataset(tiny_dataset, "train")
    flipped = YoloDataset(tiny_dataset, "train", augment=True, flip_prob=1.0, brightness=(1, 1))
    a, b = plain[0], flipped[0]
    assert torch.equal(a["image"].flip(-1), b["image"])
    w = a["heatmap"].shape[-1]
    ya, xa = divmod(int(a["heatmap"].argmax()), w)
    yb, xb = divmod(int(b["heatmap"].argmax()), w)
    assert ya == yb
    assert abs((w - 1 - xa) - xb) <= 1  # the mirrored centre cell, up to flooring


def test_training_crops_hold_the_whole_box_and_its_pixels(tiny_dataset: Path) -> None:
    whole = YoloDataset(tiny_dataset, "train")
    cropped = YoloDataset(tiny_dataset, "train", augment=True, crop=(160, 120), seed=3)
    for i in range(len(whole)):
        assert cropped.resolution(i) == (160, 120)
        full = whole.image(i)
        (box,) = whole.boxes(i)
        for _ in range(5):
            img, boxes = cropped._random_crop(full, [box], 160, 120)
            assert img.shape == (120, 160, 3)
            (moved,) = boxes
            dx, dy = box[0] - moved[0], box[1] - moved[1]
            assert moved[2] - moved[0] == pytest.approx(box[2] - box[0])  # not clipped
            assert moved[3] - moved[1] == pytest.approx(box[3] - box[1])
            x, y = round(dx), round(dy)
            assert dx == x and dy == y  # whole-pixel shifts
            assert np.array_equal(img, full[y : y + 120, x : x + 160])


def test_kept_frames_repeat_the_reads_without_the_files(tiny_dataset: Path, tmp_path: Path) -> None:
    copy = tmp_path / "data"
    shutil.copytree(tiny_dataset, copy)
    read = YoloDataset(tiny_dataset, "train", augment=True, crop=(160, 120), seed=5)
    kept = YoloDataset(copy, "train", augment=True, crop=(160, 120), seed=5, cache=True)
    for epoch in range(2):
        for i in range(len(kept)):  # the same crops, flips and gains as reading the files
            assert torch.equal(kept[i]["image"], read[i]["image"]), (epoch, i)
        shutil.rmtree(copy / "images", ignore_errors=True)  # now only kept frames serve
    for i in range(len(kept)):  # augmenting never wrote into a kept frame
        assert np.array_equal(kept.image(i), read.image(i))
    preloaded = YoloDataset(
        tiny_dataset, "train", augment=True, crop=(160, 120), seed=5, cache=True
    )
    preloaded.preload(threads=2)
    assert preloaded.frames is not None and len(preloaded.frames) == len(preloaded)
    again = YoloDataset(tiny_dataset, "train", augment=True, crop=(160, 120), seed=5)
    for i in range(len(again)):  # decoding up front draws nothing
        assert torch.equal(preloaded[i]["image"], again[i]["image"]), i
    with pytest.raises(DatasetError, match="preload needs cache=True"):
        again.preload()
    whole = YoloDataset(tiny_dataset, "train", cache=True)
    whole[0]["image"].zero_()  # a caller may write into its tensor, not into the cache
    assert torch.equal(whole[0]["image"], YoloDataset(tiny_dataset, "train")[0]["image"])


def _loaded_twice(dataset: YoloDataset, workers: int) -> list[torch.Tensor]:
    """Frame 0, six times, through a loader with ``workers`` processes (seeded)."""
    torch.manual_seed(7)
    loader = torch.utils.data.DataLoader(
        dataset, sampler=[0] * 6, batch_size=1, num_workers=workers, worker_init_fn=_seed_worker
    )
    return [batch["image"][0] for batch in loader]


def test_loader_workers_draw_their_own_augmentations(tiny_dataset: Path) -> None:
    augmented = YoloDataset(tiny_dataset, "train", augment=True, crop=(160, 120), seed=3)
    frames = _loaded_twice(augmented, workers=2)
    # Items alternate between the two workers: a copied generator would give each
    # pair the same crop, flip and gain.
    assert not any(torch.equal(frames[k], frames[k + 1]) for k in (0, 2, 4))
    again = _loaded_twice(augmented, workers=2)
    assert all(torch.equal(a, b) for a, b in zip(frames, again, strict=True))


def test_tiny_training_and_evaluation(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "det.pt"
    config = TrainDetectorConfig(
        data=tiny_dataset,
        out=out,
        epochs=30,
        batch=4,
        lr=5e-3,
        threads=1,
        workers=1,
        evaluate_val=False,
        crop=None,
    )
    summary = train(config)
    assert out.is_file()
    assert summary["steps"] == 60  # one worker, kept across the epochs
    losses = summary["step_losses"]
    assert np.mean(losses[-4:]) < 0.6 * np.mean(losses[:4])
    report = evaluate(out, tiny_dataset, "test", threshold=0.05)
    for key in ("precision", "recall", "mean_iou", "detection_rate"):
        value = report[key]
        assert value is None or 0.0 <= value <= 1.0, key
    assert report["visible_frames"] == 4
    assert report["detection_rate"] is not None
    assert set(report["by_distance"]) == {"0-10m", "10-20m", "20m+"}
    conditions = {"fog", "clear", "night", "day", "textured", "plain"}
    assert set(report["by_condition"]) == conditions | {
        "blurred",
        "sharp",
        "jpeg",
        "raw",
        "below",
        "level",
        "unimpaired",
    }
    meta = read_meta(tiny_dataset, "test")
    for flag, (yes, no) in {
        "textured": ("textured", "plain"),
        "blur": ("blurred", "sharp"),
        "jpeg_quality": ("jpeg", "raw"),
        "below": ("below", "level"),
    }.items():
        count = sum(bool(r.get(flag)) for r in meta)
        assert report["by_condition"][yes]["frames"] == count, flag
        assert report["by_condition"][no]["frames"] == 4 - count, flag
    unimpaired = [
        r for r in meta if not any(r[f] for f in ("fog", "night", "blur", "jpeg_quality"))
    ]
    assert report["by_condition"]["unimpaired"]["frames"] == len(unimpaired)
    assert sum(v["frames"] for v in report["by_distance"].values()) == 4
    assert set(report["by_box_size"]) == {"<4px", "4-8px", "8-16px", "16px+"}
    assert sum(v["visible_frames"] for v in report["by_box_size"].values()) == 4
    assert set(report["by_contrast"]) == {"<3sd", "3-10sd", "10sd+"}
    assert sum(v["visible_frames"] for v in report["by_contrast"].values()) == 4
    assert set(report["misses"]) == set(MISS_KINDS)
    assert sum(report["misses"].values()) == 4
    assert report["misses"]["found"] == round(report["detection_rate"] * 4)
    for kind in MISS_KINDS:  # each breakdown counts every visible frame once
        by_contrast = [v["misses"][kind] for v in report["by_contrast"].values()]
        assert sum(by_contrast) == report["misses"][kind]


def test_each_kind_of_miss_by_hand() -> None:
    truth = [(10.0, 10.0, 20.0, 20.0)]
    on = Detection(10.0, 10.0, 20.0, 19.0, 0.9)  # IoU 0.9
    beside = Detection(15.0, 10.0, 25.0, 20.0, 0.9)  # IoU 1/3
    away = Detection(50.0, 50.0, 60.0, 60.0, 0.9)
    faint_on = Detection(10.0, 10.0, 20.0, 19.0, 0.1)
    faint_beside = Detection(15.0, 10.0, 25.0, 20.0, 0.1)
    faint_away = Detection(50.0, 50.0, 60.0, 60.0, 0.2)
    assert miss_kind(truth, [on, away], [on, away]) == "found"
    assert miss_kind(truth, [beside, on], [beside, on]) == "misfit"  # the best box decides
    assert miss_kind(truth, [away, on], [away, on]) == "elsewhere"
    assert miss_kind(truth, [], [faint_away, faint_on]) == "below_threshold"
    assert miss_kind(truth, [], [faint_away, faint_beside, faint_on]) == "misfit"
    assert miss_kind(truth, [], [faint_away]) == "no_box"
    assert miss_kind(truth, [], []) == "no_box"
    two = [(10.0, 10.0, 20.0, 20.0), (100.0, 10.0, 110.0, 20.0)]
    assert miss_kind(two, [Detection(100.0, 10.0, 110.0, 20.0, 0.9)], []) == "found"


def test_the_evaluate_command_prints_and_writes_the_report(
    tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report" / "test.json"
    args = ["--data", str(tiny_dataset), "--threshold", "0.2", "--out", str(out)]
    assert evaluate_main(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    assert printed["split"] == "test" and printed["threshold"] == 0.2
    assert printed["visible_frames"] == 4
    assert printed == evaluate(DEFAULT_WEIGHTS, tiny_dataset, "test", threshold=0.2, threads=1) | {
        "ms_per_frame": printed["ms_per_frame"]
    }
    assert evaluate_main([*args[:2], "--threshold", "1.5"]) == 2
    assert "threshold: 1.5" in capsys.readouterr().err
    assert evaluate_main([*args[:2], "--split", "nope"]) == 2
    assert "nope.jsonl: missing" in capsys.readouterr().err
    assert evaluate_main([*args[:2], "--weights", str(tmp_path / "none.pt")]) == 2
    assert "no such weights file" in capsys.readouterr().err
    assert evaluate_main([*args[:2], "--runtime", "onnxruntime", "--precision", "bf16"]) == 2
    assert "runtime onnxruntime runs float32 only" in capsys.readouterr().err


def test_box_contrast_tells_a_drone_from_noise() -> None:
    rng = np.random.default_rng(0)
    image = np.clip(rng.normal(120.0, 4.0, (40, 60, 3)), 0, 255).astype(np.uint8)
    box = (20.0, 10.0, 26.0, 13.0)
    faint = box_contrast(image, box)
    assert faint < 3.0  # noise only: its largest pixel is a few sd at most
    image[10:13, 21:25] = 30  # a dark drone inside the box
    assert box_contrast(image, box) > 10.0
    flat = np.full((40, 60, 3), 90, dtype=np.uint8)
    flat[10:13, 20:26] = 80
    assert box_contrast(flat, box) == 10.0  # 10 grey levels over the floor of 1
    assert box_contrast(flat, (0.0, 0.0, 60.0, 40.0)) == 0.0  # no surroundings in the frame


def test_oracle_noise_from_an_evaluation_by_hand() -> None:
    evaluation = {
        "edge_jitter": 0.12,
        "by_distance": {
            "0-10m": {"detection_rate": 1.0},
            "10-20m": {"detection_rate": 0.95},
            "20m+": {"detection_rate": None},
        },
    }
    assert oracle_noise(evaluation) == OracleNoise(
        edge_jitter=0.12, miss_rate=[(5.0, 0.0), (15.0, 0.05)]
    )


def test_threshold_is_the_lowest_with_few_false_alarms() -> None:
    rows: list[SweepRow] = [
        {"threshold": 0.05, "detection_rate": 0.999, "false_alarm_rate": 0.2},
        {"threshold": 0.1, "detection_rate": 0.998, "false_alarm_rate": 0.04},
        {"threshold": 0.2, "detection_rate": 0.99, "false_alarm_rate": 0.0},
    ]
    assert choose_threshold(rows) == 0.1
    assert choose_threshold(rows, max_false_alarm=0.0) == 0.2
    assert choose_threshold(rows[:2], max_false_alarm=0.0) == 0.1  # none passes: the highest
    with pytest.raises(CardError, match="no thresholds"):
        choose_threshold([])


def test_threshold_is_set_on_val_without_a_calibration_split(tmp_path: Path) -> None:
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "val.jsonl").write_text('{"positive": false}\n')
    assert threshold_split(tmp_path) == "val"
    (tmp_path / "meta" / "calib.jsonl").write_text("")  # a dataset made with --calib 0
    assert threshold_split(tmp_path) == "val"
    (tmp_path / "meta" / "calib.jsonl").write_text('{"positive": false}\n')
    assert threshold_split(tmp_path) == "calib"


def test_threshold_sweep_and_set_threshold(tiny_dataset: Path, tmp_path: Path) -> None:
    path = tmp_path / "det.pt"
    torch.manual_seed(0)
    save_weights(path, CenterNet())
    rows = threshold_sweep(path, tiny_dataset, "test", thresholds=(0.005, 0.5))
    assert [r["threshold"] for r in rows] == [0.005, 0.5]
    low, high = rows[0]["detection_rate"], rows[1]["detection_rate"]
    assert low is not None and high is not None and high <= low
    assert rows[0]["false_alarm_rate"] is None  # the split has no empty frame
    with pytest.raises(CardError, match="no empty frames"):
        choose_threshold(rows)
    # The calibration split: empty frames only, so false alarms and no detection rate.
    assert threshold_split(tiny_dataset) == "calib"
    calib = threshold_sweep(path, tiny_dataset, "calib", thresholds=(0.0, 0.5, 1.01))
    assert [r["detection_rate"] for r in calib] == [None, None, None]
    assert [r["false_alarm_rate"] for r in calib][::2] == [1.0, 0.0]  # all boxed, none
    first_clean = next(r["threshold"] for r in calib if r["false_alarm_rate"] == 0.0)
    assert choose_threshold(calib, max_false_alarm=0.0) == first_clean
    set_threshold(path, 0.2)
    assert load_weights(path).config.threshold == 0.2


def test_batchnorm_folding_keeps_the_outputs() -> None:
    torch.manual_seed(1)
    model = CenterNet().eval()
    for module in model.modules():  # trained-looking statistics, so folding matters
        if isinstance(module, torch.nn.BatchNorm2d):
            assert module.running_mean is not None and module.running_var is not None
            module.running_mean.uniform_(-1.0, 1.0)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-1.0, 1.0)
    folded = fold_batchnorm(model)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    images = torch.randint(0, 256, (2, 3, 120, 160), dtype=torch.uint8)
    with torch.inference_mode():
        assert torch.allclose(model(images), folded(images), atol=1e-4)
    assert Detector(model).parameters == count_parameters(model)
    # A depthwise conv folds too: the fused conv keeps the groups (a neck tried at stride 2).
    h = model.config.head_channels
    model.neck = torch.nn.Sequential(
        torch.nn.Conv2d(h, h, 3, padding=1, groups=h, bias=False),
        torch.nn.BatchNorm2d(h),
        torch.nn.ReLU(),
    ).eval()
    assert model.neck[1].running_var is not None
    model.neck[1].running_var.uniform_(0.5, 2.0)
    folded = fold_batchnorm(model)
    with torch.inference_mode():
        assert torch.allclose(model(images), folded(images), atol=1e-4)


@pytest.mark.parametrize("runtime", ["torch", "onnxruntime"])
def test_compiled_graphs_give_the_eager_boxes_per_frame_size(
    monkeypatch: pytest.MonkeyPatch, runtime: Runtime
) -> None:
    model = load_weights(DEFAULT_WEIGHTS)
    compiled = Detector(model, precision="fp32", runtime=runtime)
    eager = Detector(model, compiled=False, precision="fp32")
    rng = np.random.default_rng(4)
    monkeypatch.setattr(model_module, "COMPILED_SIZES", 3)
    sizes = [(120, 160), (100, 150), (240, 320), (60, 80)]  # 100x150 pads to 112x160
    for height, width in sizes:
        for batch in (1, 3):
            frames = [
                rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(batch)
            ]
            mine = compiled.detect_batch(frames, threshold=0.01)
            theirs = eager.detect_batch(frames, threshold=0.01)
            assert [len(d) for d in mine] == [len(d) for d in theirs]
            assert sum(len(d) for d in mine) > 0  # boxes to compare
            for a, b in zip(
                (d for ds in mine for d in ds), (d for ds in theirs for d in ds), strict=True
            ):
                # a float's order of sums: 1e-5 of a noise frame's boxes of up to 256 px
                assert a.box() == pytest.approx(b.box(), abs=1e-3, rel=1e-4)
                assert a.confidence == pytest.approx(b.confidence, abs=1e-5)
    assert list(compiled.graphs) == sizes[:3]  # the fourth size ran eagerly
    assert not eager.graphs


@pytest.mark.parametrize("runtime", ["torch", "onnxruntime"])
def test_a_stride_2_model_compiles_to_its_eager_boxes(runtime: Runtime) -> None:
    torch.manual_seed(3)
    model = CenterNet(DetectorConfig(stride=2)).eval()
    compiled = Detector(model, precision="fp32", runtime=runtime)
    eager = Detector(model, compiled=False, precision="fp32")
    frame = np.random.default_rng(5).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    mine, theirs = compiled.detect(frame, 0.0), eager.detect(frame, 0.0)
    assert len(mine) == len(theirs) == model.config.top_k
    for a, b in zip(mine, theirs, strict=True):
        assert a.box() == pytest.approx(b.box(), abs=1e-3)
        assert a.confidence == pytest.approx(b.confidence, abs=1e-5)
    assert list(compiled.graphs) == [(120, 160)]


def test_native_bf16_is_read_from_the_cpu_flags(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 avx512f avx512_bf16\n")
    assert native_bf16(info) is True
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx avx2\nbugs\t\t: avx512_bf16\n")
    assert native_bf16(info) is False  # only the flags line counts
    info.write_text("processor\t: 0\n")
    assert native_bf16(info) is None
    assert native_bf16(tmp_path / "missing") is None


def test_auto_precision_is_bfloat16_only_where_the_cpu_has_it(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 amx_bf16\n")
    assert resolve_precision("auto", info) == "bf16"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx avx2\n")
    assert resolve_precision("auto", info) == "fp32"
    assert resolve_precision("auto", tmp_path / "missing") == "fp32"  # unknown: the safe one
    assert resolve_precision("bf16", info) == "bf16"  # asked for: emulated, but as asked
    assert resolve_precision("fp32", tmp_path / "missing") == "fp32"


def test_training_takes_auto_as_the_cpu_allows_and_warns_of_emulated_bf16(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``auto`` trains in bfloat16 only where it is native; bfloat16 asked for by name
    where it would be emulated (several times slower) still runs, with a warning."""
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx avx2\n")
    assert training_precision("auto", "chaser detector train", info) == "fp32"
    assert training_precision("fp32", "chaser detector train", info) == "fp32"
    assert capsys.readouterr().err == ""
    assert training_precision("bf16", "chaser detector train-crops", info) == "bf16"
    warning = capsys.readouterr().err
    assert warning.startswith("chaser detector train-crops: this CPU has no native bfloat16")
    assert "--precision auto takes fp32 here" in warning
    info.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 avx512_bf16\n")
    assert training_precision("auto", "chaser detector train", info) == "bf16"
    assert training_precision("bf16", "chaser detector train", info) == "bf16"
    assert capsys.readouterr().err == ""


def test_a_bfloat16_detector_keeps_float32_weights_and_answers() -> None:
    """The weights are cast in the detector's own copy, not the caller's model, and the
    boxes come out as Python floats either way."""
    torch.manual_seed(0)
    model = CenterNet().eval()
    detector = Detector(model, precision="bf16")
    assert detector.precision == "bf16"
    assert next(detector.model.parameters()).dtype == torch.bfloat16
    assert next(model.parameters()).dtype == torch.float32
    frame = np.random.default_rng(1).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    found = detector.detect(frame, 0.0)
    assert found and all(isinstance(v, float) for d in found for v in (*d.box(), d.confidence))


def test_train_cli_sets_the_architecture(
    tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "wide.pt"
    common = ["--data", str(tiny_dataset), "--epochs", "1", "--max-steps", "1", "--batch", "4"]
    assert train_main([*common, "--out", str(out), "--channels", "4,8,12,24"]) == 0
    assert load_weights(out).config.channels == (4, 8, 12, 24)
    fine = tmp_path / "fine.pt"
    assert train_main([*common, "--out", str(fine), "--stride", "2", "--head-channels", "16"]) == 0
    model = load_weights(fine)
    assert (model.config.stride, model.config.head_channels) == (2, 16)
    with torch.no_grad():
        assert model(torch.zeros(1, 3, 120, 160)).shape == (1, 5, 60, 80)
    for bad in (["--channels", "8,16"], ["--stride", "8"]):
        with pytest.raises(SystemExit) as refused:
            train_main([*common, "--out", str(tmp_path / "bad.pt"), *bad])
        assert refused.value.code == 2
    thin = [*common, "--out", str(tmp_path / "thin.pt"), "--head-channels", "4"]
    assert train_main(thin) == 2  # under the field's least width: refused before training
    assert not (tmp_path / "thin.pt").exists()
    zero = [*common, "--out", str(tmp_path / "thin.pt"), "--channels", "8,0,48,96"]
    assert train_main(zero) == 2  # a width of 0: the field refuses it by name
    assert not (tmp_path / "thin.pt").exists()
    # A value out of its range is refused by name, before any training.
    assert train_main([*common, "--out", str(tmp_path / "lr.pt"), "--lr", "-1"]) == 2
    assert "lr\n  Input should be greater than 0" in capsys.readouterr().err
    assert not (tmp_path / "lr.pt").exists()
    # Fine-tuning at other widths than the init weights' is refused by name, not by torch.
    with pytest.raises(DetectorError, match="other widths"):
        train_main(
            [
                *common,
                "--out",
                str(tmp_path / "ft.pt"),
                "--init",
                str(out),
                "--channels",
                "8,16,48,96",
            ]
        )
    assert not (tmp_path / "ft.pt").exists()
    # Fine-tuning stride-4 weights at stride 2 is refused by name: they lack its layer.
    with pytest.raises(DetectorError, match="lat2"):
        train_main([*common, "--out", str(tmp_path / "ft.pt"), "--init", str(out), "--stride", "2"])
    assert not (tmp_path / "ft.pt").exists()


def test_train_cli_sets_the_crop(
    tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--crop W,H`` trains on crops of that size (``none``: whole frames), and the
    weights record it, so a card tells which crops its run used."""
    common = ["--data", str(tiny_dataset), "--epochs", "1", "--max-steps", "1", "--batch", "4"]
    for text, crop in (("96,72", [96, 72]), ("none", None)):
        out = tmp_path / f"{text}.pt"
        assert train_main([*common, "--out", str(out), "--crop", text]) == 0
        assert weights_extra(out)["train"]["crop"] == crop
    for bad in ("96", "96,x", "96,72,3"):  # not two integers: argparse refuses them
        with pytest.raises(SystemExit) as refused:
            train_main([*common, "--out", str(tmp_path / "bad.pt"), "--crop", bad])
        assert refused.value.code == 2
    # A size under 1 is the field's to refuse, by name, from the CLI as from Python.
    assert train_main([*common, "--out", str(tmp_path / "bad.pt"), "--crop", "0,72"]) == 2
    assert "crop.0\n  Input should be greater than 0" in capsys.readouterr().err
    assert not (tmp_path / "bad.pt").exists()
    with pytest.raises(ValueError, match=r"crop\.1"):
        TrainDetectorConfig(data=tiny_dataset, out=tmp_path / "bad.pt", crop=(96, -1))
    with pytest.raises(ValueError, match=r"channels\.1"):
        DetectorConfig(channels=(8, 0, 48, 96))


def test_the_same_data_and_seed_train_the_same_weights(tiny_dataset: Path, tmp_path: Path) -> None:
    """With a cycle the clock never refits, a run repeats bit for bit: crops, flips and
    gains drawn in a loader process, the shipped recipe's losses."""
    recipe = {"regress_area": "neighbourhood", "min_radius": 1, "iou_weight": 1.0}
    config = TrainDetectorConfig(
        data=tiny_dataset,
        out=tmp_path / "a.pt",
        epochs=3,
        batch=4,
        threads=1,
        workers=1,
        evaluate_val=False,
        negative_weight=10.0,
        **recipe,
    )
    runs = [
        train(config.model_copy(update={"out": tmp_path / name, "seed": seed}))
        for name, seed in (("a.pt", 0), ("b.pt", 0), ("c.pt", 1))
    ]
    assert all(r["shortest_schedule_steps"] == r["steps"] == 6 for r in runs)
    a, b, c = (torch.load(tmp_path / f"{n}.pt", weights_only=True)["state_dict"] for n in "abc")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)  # the seed does draw the run


def test_bf16_autocast_trains_repeatably_and_saves_float32(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """``precision="bf16"`` changes the arithmetic (the weights differ from float32's),
    repeats bit for bit (again with the frames decoded up front: the cache draws
    nothing), and saves the usual file: float32 tensors in the contiguous layout,
    though they trained channels-last."""
    config = TrainDetectorConfig(
        data=tiny_dataset,
        out=tmp_path / "fp32.pt",
        epochs=3,
        batch=4,
        threads=1,
        evaluate_val=False,
        iou_weight=1.0,
    )
    assert config.channels_last
    names = ("fp32.pt", "bf16.pt", "bf16_again.pt")
    updates: list[dict[str, Any]] = [
        {"precision": "fp32"},
        {"precision": "bf16"},
        {"precision": "bf16", "cache_frames": True},
    ]
    runs = [
        train(config.model_copy(update={"out": tmp_path / name, **update}))
        for name, update in zip(names, updates, strict=True)
    ]
    assert runs[2]["decode_seconds"] > 0.0 == runs[1]["decode_seconds"]
    assert all(math.isfinite(loss) for r in runs for loss in r["step_losses"])
    fp32, bf16, again = (
        torch.load(tmp_path / name, weights_only=True)["state_dict"] for name in names
    )
    assert all(torch.equal(bf16[k], again[k]) for k in bf16)
    assert not all(torch.equal(bf16[k], fp32[k]) for k in bf16)
    for state in (fp32, bf16):
        assert all(t.is_contiguous() for t in state.values())
        assert {t.dtype for t in state.values()} <= {torch.float32, torch.int64}
    assert weights_extra(tmp_path / "bf16.pt")["train"]["precision"] == "bf16"
    assert [r["precision"] for r in runs] == ["fp32", "bf16", "bf16"]  # what ran
    assert weights_extra(tmp_path / "bf16.pt")["run"]["precision"] == "bf16"


def _planned_1000_steps(data: Path, tmp_path: Path, max_minutes: float) -> TrainDetectorConfig:
    """500 epochs of the tiny dataset's 2 steps each, under a time limit for a fake clock.

    The clock is fake, so the steps' own cost tells nothing: a network a few channels
    wide on 64x48 crops of frames decoded up front keeps the thousand steps to seconds."""
    return TrainDetectorConfig(
        data=data,
        out=tmp_path / "det.pt",
        epochs=500,
        batch=4,
        threads=1,
        max_minutes=max_minutes,
        evaluate_val=False,
        crop=(64, 48),
        cache_frames=True,
        model=DetectorConfig(channels=(4, 4, 8, 8), head_channels=8),
    )


def test_time_limit_shortens_the_cycle_instead_of_cutting_it(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """On a fake clock of 10 ms a reading: 3 readings an epoch of 2 steps, 15 ms a step."""
    readings = iter(range(1_000_000))

    def clock() -> float:
        return next(readings) * 0.01

    config = _planned_1000_steps(tiny_dataset, tmp_path, 0.02)  # 1.2 s: about 80 of them
    summary = train(config, clock=clock)
    # At step 50 the clock reads 0.74 s, so the cycle is fitted to 50 + 31 steps, and
    # the run ends where the cycle does.
    assert summary["stopped_by"] == "max_minutes"
    assert summary["schedule_steps"] == summary["shortest_schedule_steps"] == 81
    assert summary["steps"] == 81
    assert load_weights(config.out).config == config.model
    update = {"epochs": 2, "out": tmp_path / "two.pt", "max_minutes": 30.0}
    full = train(config.model_copy(update=update))
    assert (full["stopped_by"], full["steps"], full["schedule_steps"]) == ("epochs", 4, 4)
    assert full["shortest_schedule_steps"] == 4  # never refitted
    assert weights_extra(full["out"])["run"]["shortest_schedule_steps"] == 4


def test_a_slow_start_within_the_first_tenth_of_the_limit_is_not_fitted_to(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """A fake clock at 2.6 ms a reading for the first 50 steps (76 readings), then 1 ms.

    At step 50 the clock reads 0.2 s of a 3 s limit: the speed so far would end the
    cycle near 780 steps, but a tenth of the limit has not passed. From 0.3 s on the speed
    so far ends the planned 1 000 steps in time, so the cycle is never refitted and the
    run repeats whatever the machine's first steps cost.
    """
    readings = iter(range(1_000_000))

    def clock() -> float:
        k = next(readings)
        return 0.0026 * min(k, 76) + 0.001 * max(0, k - 76)

    config = _planned_1000_steps(tiny_dataset, tmp_path, 0.05)  # 3 s
    summary = train(config, clock=clock)
    assert summary["stopped_by"] == "epochs"
    assert summary["steps"] == summary["schedule_steps"] == 1000
    assert summary["shortest_schedule_steps"] == 1000  # never refitted
    assert summary["seconds"] < 3.0


def test_time_limit_lengthens_the_cycle_back_when_the_machine_speeds_up(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """A fake clock at 20 ms a reading for the first 50 steps (76 readings), then 2 ms."""
    readings = iter(range(1_000_000))

    def clock() -> float:
        k = next(readings)
        return 0.02 * min(k, 76) + 0.002 * max(0, k - 76)

    config = _planned_1000_steps(tiny_dataset, tmp_path, 0.05)  # 3 s
    summary = train(config, clock=clock)
    # At step 50 (1.5 s) the cycle is fitted to 101 steps; the steps after are ten
    # times faster, so it is refitted longer, and the run uses its budget.
    assert summary["stopped_by"] == "max_minutes"
    assert 150 < summary["schedule_steps"] == summary["steps"] < 1000
    assert summary["shortest_schedule_steps"] == 101  # the record that the clock refitted it
    assert 2.7 < summary["seconds"] <= 3.0
