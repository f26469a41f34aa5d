"""The edge head: window geometry, projection targets and loss, decoding, training."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from detector_service.card import THRESHOLDS, make_card
from detector_service.data import YoloDataset
from detector_service.dataset import DatasetConfig, generate, split_digest
from detector_service.model import (
    CenterNet,
    Detection,
    Detector,
    DetectorConfig,
    DetectorError,
    fold_batchnorm,
    load_weights,
    save_weights,
)
from detector_service.refine import (
    WindowSampler,
    box_from_logits,
    crop_window,
    projection_loss,
    projection_targets,
    window_origin,
)
from detector_service.service import DetectorService
from detector_service.settings import DetectorServerSettings
from detector_service.train import TrainDetectorConfig, train


@pytest.mark.parametrize("stride", [2, 4])
def test_a_window_of_an_upsampled_map_matches_upsampling_the_whole_map(stride: int) -> None:
    torch.manual_seed(0)
    fmap = torch.randn(2, 5, 30, 40)
    full = F.interpolate(fmap, scale_factor=float(stride), mode="bilinear", align_corners=False)
    win = 32
    for x0, y0 in [
        (17, 9),
        (5 * stride, 3 * stride),
        (stride * 40 - win - 9, stride * 30 - win - 7),
    ]:
        window = crop_window(fmap, stride, 1, x0, y0, win)
        assert window.shape == (5, win, win)
        assert torch.allclose(window, full[1, :, y0 : y0 + win, x0 : x0 + win], atol=1e-5)


def test_a_window_overhanging_the_image_reads_zeros_there() -> None:
    pixels = torch.ones(1, 3, 20, 30)
    window = crop_window(pixels, 1, 0, -8, -8, 16)
    assert float(window[:, :8].abs().sum()) == 0.0 and float(window[:, :, :8].sum()) == 0.0
    assert bool((window[:, 8:, 8:] == 1.0).all())


def test_window_origin_centres_and_clamps() -> None:
    assert window_origin(50.5, 40.2, 32, 160, 120) == (34, 24)
    assert window_origin(1.0, 1.0, 32, 160, 120) == (-15, -15)
    assert window_origin(-30.0, 500.0, 32, 160, 120) == (-16, 104)  # at most half off


def test_projection_targets_mark_the_columns_and_rows_inside_the_box() -> None:
    cols, rows = projection_targets((12.0, 20.0, 15.0, 22.0), 10, 18, 8)
    assert cols.tolist() == [0, 0, 1, 1, 1, 0, 0, 0]
    assert rows.tolist() == [0, 0, 1, 1, 0, 0, 0, 0]


def test_box_from_logits_inverts_the_targets_and_picks_the_run_of_the_prior() -> None:
    win, x0, y0 = 16, 100, 50
    logits = torch.full((win, win), -5.0)
    logits[6:8, 5:9] = 3.0  # the drone: columns 5-8, rows 6-7 of the window
    logits[13, 0:2] = 3.0  # clutter in a corner, away from the regressed box
    box = box_from_logits(logits, x0, y0, prior=(104.6, 55.5, 109.4, 58.2))
    assert box == (105.0, 56.0, 109.0, 58.0)
    cols, rows = projection_targets(box, x0, y0, win)
    assert cols.nonzero().flatten().tolist() == [5, 6, 7, 8]
    assert rows.nonzero().flatten().tolist() == [6, 7]
    assert box_from_logits(torch.full((win, win), -1.0), x0, y0, (104, 55, 109, 58)) is None


def test_projection_loss_is_low_for_the_right_mask_and_ignores_invalid_windows() -> None:
    cols, rows = projection_targets((4.0, 5.0, 7.0, 7.0), 0, 0, 12)
    right = torch.full((12, 12), -8.0)
    right[5:7, 4:7] = 8.0
    wrong = torch.full((12, 12), -8.0)
    wrong[1:3, 8:11] = 8.0
    stack = torch.stack([right, wrong])
    targets = cols.expand(2, -1), rows.expand(2, -1)
    assert float(projection_loss(stack[:1], targets[0][:1], targets[1][:1], torch.ones(1))) < 0.01
    both = projection_loss(stack, *targets, torch.tensor([1.0, 1.0]))
    only_right = projection_loss(stack, *targets, torch.tensor([1.0, 0.0]))
    assert float(both) > 1.0 and float(only_right) < 0.01


def test_window_sampler_jitters_within_bounds_and_skips_large_boxes() -> None:
    sampler = WindowSampler(win=32, max_size=20.0, jitter=4)
    rng = np.random.default_rng(0)
    box = (80.0, 60.0, 86.0, 63.0)
    for _ in range(50):
        sample = sampler.sample([box], 160, 120, rng)
        assert float(sample["refine_valid"]) == 1.0
        x0, y0 = sample["refine_origin"].tolist()
        assert abs(x0 - (83 - 16)) <= 4 and abs(y0 - (61 - 16)) <= 4
        assert (
            float(sample["refine_cols"].sum()) == 6.0 and float(sample["refine_rows"].sum()) == 3.0
        )
    large = sampler.sample([(10.0, 10.0, 60.0, 30.0)], 160, 120, rng)
    assert float(large["refine_valid"]) == 0.0
    assert float(sampler.sample([], 160, 120, rng)["refine_valid"]) == 0.0


def test_detector_snaps_a_small_box_to_the_edge_heads_pixels() -> None:
    """With the edge head set by hand to fire on one dark blob, the box is the blob's."""
    torch.manual_seed(0)
    model = CenterNet(DetectorConfig(refine_channels=8, threshold=0.1))
    detector = Detector(model, precision="fp32")  # the head set by hand below is float32
    head = detector.model.refine
    assert head is not None
    image = np.full((120, 160, 3), 200, dtype=np.uint8)
    image[50:53, 70:76] = 10  # a 6 x 3 px "drone"
    # A hand-made head: the logit is 10 x -(normalised red, -1..1) - 5, > 0 where dark.
    pick_red = torch.nn.Conv2d(3 + 8 + 32, 1, 1, bias=False)
    logit = torch.nn.Conv2d(1, 1, 1)
    with torch.no_grad():
        pick_red.weight.zero_()
        pick_red.weight[0, 0] = -1.0
        logit.weight.fill_(10.0)
        nn_bias = logit.bias
        assert nn_bias is not None
        nn_bias.fill_(-5.0)
    head.layers, head.logit = torch.nn.Sequential(pick_red), logit
    features = detector.model.features(torch.from_numpy(image[None]).permute(0, 3, 1, 2))
    found = [[Detection(69.2, 49.4, 76.9, 53.8, confidence=0.9)]]
    (refined,) = detector._refined(features, found, 160, 120)
    assert refined[0].box() == (70.0, 50.0, 76.0, 53.0)
    assert refined[0].confidence == 0.9
    big = [[Detection(40.0, 20.0, 90.0, 60.0, confidence=0.9)]]  # over refine_max_size
    assert detector._refined(features, big, 160, 120) == big


def test_weights_without_an_edge_head_still_load_and_decode_as_before(tmp_path: Path) -> None:
    torch.manual_seed(0)
    path = tmp_path / "plain.pt"
    save_weights(path, CenterNet())
    model = load_weights(path)
    assert model.refine is None and model.config.refine_channels == 0
    with pytest.raises(DetectorError, match="no edge head"):
        model.refine_logits(model.features(torch.zeros(1, 3, 32, 32)), [(0, 0, 0)])


def test_the_service_snaps_with_the_edge_head_unless_told_not_to(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(0)
    path = tmp_path / "edge.pt"
    save_weights(path, CenterNet(DetectorConfig(refine_channels=8)))
    assert DetectorService.from_file(path).model_info.edge_head is True
    assert DetectorService.from_file(path, edge_head=False).model_info.edge_head is False
    monkeypatch.setenv("CHASER_DETECTOR_EDGE_HEAD", "false")
    assert DetectorServerSettings.from_env({}).edge_head is False


def test_folding_keeps_the_edge_heads_logits() -> None:
    torch.manual_seed(2)
    model = CenterNet(DetectorConfig(refine_channels=8)).eval()
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            assert module.running_mean is not None and module.running_var is not None
            module.running_mean.uniform_(-1.0, 1.0)
            module.running_var.uniform_(0.5, 2.0)
    folded = fold_batchnorm(model)
    images = torch.randint(0, 256, (1, 3, 120, 160), dtype=torch.uint8)
    windows = [(0, 40, 30), (0, -10, 100)]
    with torch.inference_mode():
        a = model.refine_logits(model.features(images), windows)
        b = folded.refine_logits(folded.features(images), windows)
    win = model.config.refine_window
    assert a.shape == (2, win, win)
    assert torch.allclose(a, b, atol=1e-4)


@pytest.fixture(scope="module")
def small_drones(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("refine") / "data"
    generate(
        DatasetConfig(
            out=out,
            train=12,
            val=2,
            test=2,
            calib=2,
            resolutions=[(160, 120)],
            negative_fraction=0.0,
        )
    )
    return out


def test_second_stage_trains_only_the_edge_head(small_drones: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    first = tmp_path / "first.pt"
    stage_one = {"train": {"epochs": 1}, "run": {"steps": 3}}
    save_weights(first, CenterNet(), extra=stage_one)
    out = tmp_path / "refined.pt"
    config = TrainDetectorConfig(
        data=small_drones,
        out=out,
        epochs=25,
        batch=4,
        lr=1e-2,
        threads=2,
        evaluate_val=False,
        init=first,
        freeze_detector=True,
        model=DetectorConfig(refine_channels=8),
    )
    summary = train(config)
    losses = summary["step_losses"]
    assert np.mean(losses[-6:]) < 0.7 * np.mean(losses[:6])
    before, after = load_weights(first).state_dict(), load_weights(out).state_dict()
    for name, value in before.items():
        assert torch.equal(value, after[name]), name  # the detector, BatchNorm stats too
    assert any(k.startswith("refine.") for k in after)
    data = YoloDataset(small_drones, "train", refine=WindowSampler(32, 20.0, 4))
    assert set(data[0]) >= {"refine_origin", "refine_cols", "refine_rows", "refine_valid"}

    card = make_card(out, small_drones, "two stages")
    assert card["init"] == stage_one  # the card tells both stages
    assert card["dataset"]["test"] == card["test"]["frames"]  # the data's own config
    assert card["dataset_digests"]["test"] == split_digest(small_drones, "test")
    # The threshold is set on the calibration split's empty frames (val has none here).
    rule = card["threshold_rule"]
    assert {k: rule[k] for k in ("split", "empty_frames", "max_false_alarm")} == {
        "split": "calib",
        "empty_frames": 2,
        "max_false_alarm": 0.05,
    }
    sweep = {row["threshold"]: row["false_alarm_rate"] for row in card["threshold_sweep_calib"]}
    assert set(sweep.values()) <= {0.0, 0.5, 1.0}  # two frames
    passing = [t for t, alarms in sweep.items() if alarms <= 0.05]
    assert card["threshold"] == (min(passing) if passing else THRESHOLDS[-1])
    assert rule["false_alarm_rate"] == sweep[card["threshold"]]
    assert rule["met"] == bool(passing)
    assert card["train"]["freeze_detector"] is True
    assert set(card["test_without_edge_head"]) >= {"detection_rate", "mean_iou", "by_resolution"}
    assert set(card["latency_ms_one_thread_without_edge_head"]) == set(
        card["latency_ms_one_thread"]
    )


def test_joint_training_learns_the_detector_and_the_edge_head(
    small_drones: Path, tmp_path: Path
) -> None:
    torch.manual_seed(0)
    out = tmp_path / "joint.pt"
    config = TrainDetectorConfig(
        data=small_drones,
        out=out,
        epochs=20,
        batch=4,
        lr=5e-3,
        threads=2,
        evaluate_val=False,
        model=DetectorConfig(refine_channels=8),
    )
    losses = train(config)["step_losses"]
    assert np.mean(losses[-6:]) < 0.6 * np.mean(losses[:6])
    model = load_weights(out)
    assert model.refine is not None and model.config.refine_channels == 8


def test_freezing_needs_init_weights_and_an_edge_head(small_drones: Path, tmp_path: Path) -> None:
    config = TrainDetectorConfig(
        data=small_drones,
        out=tmp_path / "x.pt",
        freeze_detector=True,
        model=DetectorConfig(refine_channels=8),
    )
    with pytest.raises(DetectorError, match="init weights"):
        train(config)
