"""The crop stage: window geometry and targets, the two-stage decode, its training."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

import detector_service.train_crops as train_crops_module
from detector_service.card import make_card
from detector_service.cpu import native_bf16
from detector_service.crops import (
    NEAR_MARGIN_PX,
    CropStageConfig,
    boxes_from_window,
    crop_windows,
    log_scales,
    window_sides,
    window_targets,
)
from detector_service.dataset import DatasetConfig, generate
from detector_service.model import (
    CenterNet,
    CropNet,
    Detector,
    DetectorConfig,
    DetectorError,
    fold_batchnorm,
    load_weights,
    save_weights,
)
from detector_service.service import DetectorService
from detector_service.settings import DEFAULT_WEIGHTS, DetectorServerSettings
from detector_service.train_crops import TrainCropsConfig, peak_windows, train_crops
from shared_schemas.detector import Runtime


def _frame_with_square(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """A dark 160x120 frame with a white rectangle on pixels x0..x1-1, y0..y1-1."""
    frame = np.full((120, 160, 3), 20, dtype=np.uint8)
    frame[y0:y1, x0:x1] = 240
    return frame


@pytest.mark.parametrize("side", [16.0, 32.0, 48.0, 100.0])
def test_a_window_shows_the_box_where_its_targets_say(side: float) -> None:
    box = (70.0, 50.0, 82.0, 58.0)
    frame = _frame_with_square(70, 50, 82, 58)
    centre = np.array([[75.0, 55.0]], dtype=np.float32)
    sides = np.array([side], dtype=np.float32)
    window = crop_windows(frame, centre, sides, 32)[0]
    positive, target = window_targets([box], centre, sides, 32)
    assert positive[0]
    x_lo, y_lo, x_hi, y_hi = target[0] + 16.0  # from the window's centre to its corner
    bright = window[..., 0] > 130  # half-way between the two levels
    cols, rows = np.flatnonzero(bright.any(axis=0)), np.flatnonzero(bright.any(axis=1))
    # The bright pixels' centres lie inside the target box, within a window pixel of
    # its edges (bilinear resampling smears an edge over one pixel).
    assert x_lo - 1.0 <= cols[0] + 0.5 <= x_lo + 1.0
    assert x_hi - 1.0 <= cols[-1] + 0.5 <= x_hi + 1.0
    assert y_lo - 1.0 <= rows[0] + 0.5 <= y_lo + 1.0
    assert y_hi - 1.0 <= rows[-1] + 0.5 <= y_hi + 1.0
    # And the targets go back to the frame's box.
    back = boxes_from_window(target, centre, sides, 32)[0]
    np.testing.assert_allclose(back, box, atol=1e-4)


@pytest.mark.parametrize(
    ("side", "centre"), [(100.0, (161.0, 119.0)), (200.0, (150.0, 110.0)), (256.0, (40.0, 200.0))]
)
def test_a_shrunk_window_shows_the_box_where_its_targets_say(
    side: float, centre: tuple[float, float]
) -> None:
    """Windows over twice their own pixels a side come from their region of the frame
    shrunk first: the region's offset and whole-pixel scales must land the box where
    the targets put it, at any place in the frame."""
    cx, cy = centre
    half_w, half_h = round(side / 8), round(side / 12)
    x0, y0, x1, y1 = int(cx) - half_w, int(cy) - half_h, int(cx) + half_w, int(cy) + half_h
    frame = np.full((240, 320, 3), 20, dtype=np.uint8)
    frame[y0:y1, x0:x1] = 240
    centres = np.array([centre], dtype=np.float32)
    sides = np.array([side], dtype=np.float32)
    window = crop_windows(frame, centres, sides, 32)[0]
    positive, target = window_targets([(x0, y0, x1, y1)], centres, sides, 32)
    assert positive[0]
    x_lo, y_lo, x_hi, y_hi = target[0] + 16.0
    bright = window[..., 0] > 130
    cols, rows = np.flatnonzero(bright.any(axis=0)), np.flatnonzero(bright.any(axis=1))
    assert x_lo - 1.0 <= cols[0] + 0.5 <= x_lo + 1.0
    assert x_hi - 1.0 <= cols[-1] + 0.5 <= x_hi + 1.0
    assert y_lo - 1.0 <= rows[0] + 0.5 <= y_lo + 1.0
    assert y_hi - 1.0 <= rows[-1] + 0.5 <= y_hi + 1.0


@pytest.mark.parametrize(("side", "bright_to", "dark_from"), [(32.0, 14, 20), (200.0, 18, 21)])
def test_a_window_over_the_frame_edge_repeats_the_edge_pixels(
    side: float, bright_to: int, dark_from: int
) -> None:
    frame = np.full((240, 320, 3), 20, dtype=np.uint8)
    frame[:, : int(side / 8)] = 240  # a bright left edge an eighth of the window wide
    centre = np.array([[side / 16, 120.0]])
    window = crop_windows(frame, centre, np.array([side]), 32)[0]
    # beyond the frame, the band's edge column repeated
    assert (window[:, :bright_to, 0] > 200).all()
    assert (window[:, dark_from:, 0] < 40).all()


def test_targets_mark_the_windows_centred_near_a_drone() -> None:
    box = (40.0, 40.0, 44.0, 43.0)
    m = NEAR_MARGIN_PX
    centres = np.array(
        [[42.0, 41.5], [44.0 + m - 0.01, 41.0], [44.0 + m + 0.01, 41.0], [10.0, 10.0]],
        dtype=np.float32,
    )
    positive, targets = window_targets([box], centres, np.full(4, 16.0), 32)
    assert positive.tolist() == [True, True, False, False]
    assert (targets[2:] == 0.0).all()
    np.testing.assert_allclose(targets[0], [-4.0, -3.0, 4.0, 3.0])  # twice the frame's px


def test_window_sides_follow_the_peak_and_stay_in_bounds() -> None:
    stage = CropStageConfig()
    sides = window_sides(stage, np.array([1.0, 10.0, 40.0, 500.0, np.nan]))
    assert sides.tolist() == [16.0, 30.0, 120.0, 256.0, 16.0]
    assert log_scales(np.array([32.0, 64.0]), 32).tolist() == pytest.approx([0.0, np.log(2.0)])
    with pytest.raises(ValidationError, match="min_side"):
        CropStageConfig(min_side=300.0)
    with pytest.raises(ValidationError, match="halve 3 times"):
        CropStageConfig(window=36, downsamples=3)
    with pytest.raises(ValidationError, match="not both"):
        DetectorConfig(refine_channels=8, crop_stage=CropStageConfig())


@pytest.mark.parametrize("downsamples", [2, 3])
def test_the_crop_net_gives_a_logit_and_a_box_per_window_and_folds(downsamples: int) -> None:
    torch.manual_seed(0)
    stage = CropStageConfig(width=8, downsamples=downsamples)
    net = CropNet(stage).eval()
    windows = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    out = net(windows, torch.zeros(3))
    assert out.shape == (3, 5)
    # the fully connected layer takes the flattened map: 8x8 or 4x4 of 64 channels
    assert net.head[0].in_features == 64 * (32 // 2**downsamples) ** 2 + 1
    model = CenterNet(DetectorConfig(crop_stage=stage)).eval()
    folded = fold_batchnorm(model)
    assert folded.crops is not None and model.crops is not None
    with torch.no_grad():
        expected = model.crops(windows, torch.ones(3))
        np.testing.assert_allclose(folded.crops(windows, torch.ones(3)), expected, atol=1e-4)


def test_two_stages_decode_only_peaks_that_can_reach_the_threshold(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = CenterNet(DetectorConfig(crop_stage=CropStageConfig(width=8)))
    path = tmp_path / "both.pt"
    save_weights(path, model.eval())
    loaded = load_weights(path)
    assert loaded.crops is not None
    # float32: an untrained stage's confidences tie in bfloat16, and ties sort by how
    # the kernels for one frame and for two happen to round.
    both = Detector(loaded, precision="fp32")
    one = Detector(loaded, crop_stage=False, precision="fp32")
    frame = _frame_with_square(70, 50, 76, 54)
    peaks = one.detect(frame, 0.0)
    every = both.detect(frame, 0.0)
    assert 0 < len(every) <= loaded.config.crop_stage.top_k  # type: ignore[union-attr]
    assert [d.confidence for d in every] == sorted((d.confidence for d in every), reverse=True)
    # A box's confidence is the geometric mean of the two stages': at most its peak's root.
    assert max(d.confidence for d in every) <= np.sqrt(peaks[0].confidence) + 1e-6
    t = float(np.median([d.confidence for d in every]))
    assert [d.confidence for d in both.detect(frame, t)] == [
        d.confidence for d in every if d.confidence >= t
    ]
    # One frame alone and in a batch with another give the same boxes.
    other = _frame_with_square(10, 10, 30, 30)
    batch = both.detect_batch([frame, other], 0.0)
    np.testing.assert_allclose([d.box() for d in batch[0]], [d.box() for d in every], atol=1e-4)
    assert both.detect(np.zeros((120, 160, 3), np.uint8), 0.99) == []


def test_without_the_crop_stage_the_first_stages_own_threshold_is_the_default() -> None:
    stage = CropStageConfig(width=8, first_stage_threshold=0.4)
    model = CenterNet(DetectorConfig(threshold=0.25, crop_stage=stage)).eval()
    assert Detector(model).default_threshold == 0.25
    assert Detector(model, crop_stage=False).default_threshold == 0.4
    older = CenterNet(DetectorConfig(threshold=0.25, crop_stage=CropStageConfig(width=8)))
    assert Detector(older.eval(), crop_stage=False).default_threshold == 0.25


def test_the_service_uses_the_crop_stage_unless_told_not_to(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(0)
    path = tmp_path / "both.pt"
    save_weights(path, CenterNet(DetectorConfig(crop_stage=CropStageConfig(width=8))).eval())
    info = DetectorService.from_file(path).model_info
    assert info.crop_stage is True and info.top_k == 5  # the crop stage's windows
    off = DetectorService.from_file(path, crop_stage=False).model_info
    assert off.crop_stage is False and off.top_k == 10  # the first stage's peaks
    one = tmp_path / "one.pt"
    save_weights(one, CenterNet().eval())
    assert DetectorService.from_file(one).model_info.crop_stage is False  # none to use
    monkeypatch.setenv("CHASER_DETECTOR_CROP_STAGE", "false")
    assert DetectorServerSettings.from_env({}).crop_stage is False


def test_the_service_runs_in_the_precision_it_is_told_and_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "one.pt"
    save_weights(path, CenterNet().eval())
    assert DetectorService.from_file(path, precision="bf16").model_info.precision == "bf16"
    assert DetectorService.from_file(path, precision="fp32").model_info.precision == "fp32"
    expected = "bf16" if native_bf16() else "fp32"
    assert DetectorService.from_file(path).model_info.precision == expected  # auto
    monkeypatch.setenv("CHASER_DETECTOR_PRECISION", "fp32")
    assert DetectorServerSettings.from_env({}).precision == "fp32"
    monkeypatch.setenv("CHASER_DETECTOR_PRECISION", "half")
    with pytest.raises(ValidationError, match="precision"):
        DetectorServerSettings.from_env({})


@pytest.mark.parametrize("runtime", ["torch", "onnxruntime"])
def test_the_crop_stage_compiles_once_for_any_window_count(runtime: Runtime) -> None:
    model = load_weights(DEFAULT_WEIGHTS)
    assert model.crops is not None  # the shipped weights have a crop stage
    compiled = Detector(model, precision="fp32", runtime=runtime)
    eager = Detector(model, compiled=False, precision="fp32")
    rng = np.random.default_rng(7)
    noise = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(3)]
    counts = []
    for frames, threshold in (([noise[0]], 0.5), (noise, 0.01), ([noise[1]], 0.01)):
        mine = compiled.detect_batch(frames, threshold)
        theirs = eager.detect_batch(frames, threshold)
        assert [len(d) for d in mine] == [len(d) for d in theirs]
        for a, b in zip(
            (d for ds in mine for d in ds), (d for ds in theirs for d in ds), strict=True
        ):
            assert a.box() == pytest.approx(b.box(), abs=1e-3)
            assert a.confidence == pytest.approx(b.confidence, abs=1e-5)
        counts.append(sum(len(d) for d in mine))
    assert counts[1] > counts[2] > 0  # one graph ran over different numbers of windows
    assert compiled.crop_graph is not None and eager.crop_graph is None


@pytest.fixture(scope="module")
def drones(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("crops") / "data"
    generate(
        DatasetConfig(
            out=out,
            train=16,
            val=2,
            test=4,
            calib=3,
            resolutions=[(160, 120), (320, 240)],
            negative_fraction=0.2,
        )
    )
    return out


def test_peak_windows_hold_the_peaks_and_jittered_drones(drones: Path) -> None:
    from detector_service.data import YoloDataset

    torch.manual_seed(0)
    detector = Detector(CenterNet().eval())
    data = YoloDataset(drones, "train")
    stage = CropStageConfig()
    windows = peak_windows(detector, data, stage, 2, np.random.default_rng(0))
    with_drone = sum(bool(data.boxes(i)) for i in range(len(data)))
    assert len(windows.positive) == windows.from_peaks + 2 * with_drone
    assert windows.from_peaks <= stage.top_k * len(data)
    assert windows.pixels.shape[1:] == (32, 32, 3)
    # The jittered windows sit on their drone: nearly all of them are positive (a
    # thin box's centre can move off it across its short side).
    assert int(windows.positive.sum()) >= 0.9 * 2 * with_drone
    assert (np.abs(windows.targets[~windows.positive]) == 0.0).all()


def test_train_crops_keeps_the_first_stage_and_adds_the_second(
    drones: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torch.manual_seed(0)
    first = tmp_path / "first.pt"
    save_weights(first, CenterNet().eval(), extra={"train": {"epochs": 1}, "run": {"steps": 3}})
    out = tmp_path / "both.pt"
    config = TrainCropsConfig(
        data=drones,
        weights=first,
        out=out,
        stage=CropStageConfig(width=8),
        epochs=30,
        batch=16,
        lr=1e-2,
        precision="fp32",
    )
    summary = train_crops(config)
    losses = summary["epoch_losses"]
    assert len(losses) == 30 and losses[-1] < 0.7 * losses[0]
    printed = capsys.readouterr()  # progress on stderr: the command's stdout is its summary
    assert printed.out == ""
    progress = [json.loads(line) for line in printed.err.splitlines() if line.startswith("{")]
    assert [row["epoch"] for row in progress[1:]] == list(range(30))
    assert progress[0]["windows"] == summary["windows"]
    before, after = load_weights(first).state_dict(), load_weights(out).state_dict()
    for name, value in before.items():
        assert torch.equal(value, after[name]), name
    assert any(k.startswith("crops.") for k in after)
    stage = load_weights(out).config.crop_stage
    assert stage is not None and stage.first_stage_threshold == load_weights(first).config.threshold
    card = make_card(out, drones, "two stages")
    assert card["architecture"]["crop_stage"]["width"] == 8
    assert card["train"] == {"epochs": 1}  # the first stage's record, and the second's
    assert card["crops"]["run"]["steps"] == summary["steps"] == 30 * (summary["windows"] // 16)
    assert card["crops"]["run"]["precision"] == "fp32"  # what ran, beside what was asked
    # Scored in float32, and in bfloat16 beside it where this CPU has it natively.
    assert card["inference_precision"] == card["test"]["inference_precision"] == "fp32"
    if native_bf16():
        assert set(card["latency_ms_one_thread_bf16"]) == set(card["latency_ms_one_thread"])
        bf16, fp32 = card["test_bf16"]["misses"], card["test"]["misses"]
        assert sum(bf16.values()) == sum(fp32.values()) > 0  # the same frames
    else:
        assert card["test_bf16"] is None and card["latency_ms_one_thread_bf16"] is None
    # PyTorch's graphs, and ONNX Runtime's beside them (what auto serves in float32).
    assert card["inference_runtime"] == card["test"]["inference_runtime"] == "torch"
    assert set(card["latency_ms_one_thread_onnxruntime"]) == set(card["latency_ms_one_thread"])
    onnx, reference = card["test_onnxruntime"]["misses"], card["test"]["misses"]
    assert sum(onnx.values()) == sum(reference.values()) > 0  # the same frames
    with pytest.raises(DetectorError, match="one-stage"):
        train_crops(config.model_copy(update={"weights": out, "out": tmp_path / "x.pt"}))
    more_peaks = config.stage.model_copy(update={"top_k": 11})  # the first stage decodes 10
    with pytest.raises(DetectorError, match=r"stage\.top_k 11"):
        train_crops(config.model_copy(update={"stage": more_peaks, "out": tmp_path / "y.pt"}))


def test_train_crops_cli_passes_the_stage_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The crop stage's options on the command line reach the config it trains with
    (the card test compares the shipped command with the record, but at the defaults)."""
    seen: list[TrainCropsConfig] = []

    def record(config: TrainCropsConfig) -> dict[str, int]:
        seen.append(config)
        return {}

    monkeypatch.setattr(train_crops_module, "train_crops", record)
    argv = ["--data", str(tmp_path), "--weights", "one.pt", "--out", "both.pt"]
    options = ["--width", "8", "--downsamples", "3", "--top-k", "7", "--jitter-windows", "3"]
    assert train_crops_module.main([*argv, *options, "--window", "48"]) == 0
    (config,) = seen
    stage = config.stage
    assert (stage.width, stage.window, stage.downsamples, stage.top_k) == (8, 48, 3, 7)
    assert config.jitter_windows == 3
    assert config.precision == "auto"  # the default: bfloat16 only where it is native
    assert train_crops_module.main([*argv, "--precision", "fp32"]) == 0
    assert seen[-1].precision == "fp32"


def test_train_crops_cli_refuses_a_bad_option_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--data", str(tmp_path), "--weights", "one.pt", "--out", "both.pt", "--top-k", "0"]
    assert train_crops_module.main(argv) == 2
    assert "top_k" in capsys.readouterr().err
    # 36 does not halve three times to whole pixels
    bad_window = [*argv[:-2], "--window", "36", "--downsamples", "3"]
    assert train_crops_module.main(bad_window) == 2
    assert "window 36" in capsys.readouterr().err
