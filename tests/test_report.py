"""The evaluation report: every figure from synthetic data, and notes where data is absent."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared_schemas.config import MIXED_STEPS
from trainer_client.evaluate import EvalConfig, summarise
from trainer_client.metrics import EpisodeTrace
from trainer_client.report import PLOTS, moving_average, write_report

ALL_FIGURES = [p.name for p in PLOTS]
ODD_SCENARIO = "custom:a<b&c>"
ODD_SCENARIO_MD = r"custom:a\<b&c\>"  # no inline HTML for a Markdown renderer


def make_trace(
    scenario: str,
    controller: str,
    planned: int,
    visible_steps: int,
    flown: int | None = None,
    terminated: bool = False,
    seed: int = 0,
) -> EpisodeTrace:
    """``flown`` steps (default ``planned``), the intruder seen on the first ``visible_steps``."""
    n = planned if flown is None else flown
    rng = np.random.default_rng(seed)
    visible = np.arange(n) < visible_steps
    track = np.where(visible, rng.uniform(-20, 5, n), -100.0)
    align = np.where(visible, rng.uniform(-50, 10, n), -150.0)
    penalty = np.zeros(n)
    t = np.arange(n) * 0.1
    intruder = np.stack([5 * t, 10 * np.sin(t / 3), np.full(n, 10.0)], axis=1)
    chaser = intruder - np.array([6.0, 0.0, 0.0]) + rng.normal(0, 0.5, (n, 3))
    value = np.full(n, np.nan) if controller == "pid" else rng.normal(-50, 5, n)
    return EpisodeTrace(
        scenario=scenario,
        seed=seed,
        controller=controller,
        planned_steps=planned,
        reward=0.4 * track + 0.4 * align + 0.2 * penalty,
        track=track,
        align=align,
        penalty=penalty,
        visible=visible,
        distance=np.linalg.norm(chaser - intruder, axis=1),
        trajectory_error=np.abs(rng.normal(1.0, 0.3, n)),
        chaser_xyz=chaser,
        intruder_xyz=intruder,
        chaser_yaw=np.zeros(n),
        box=np.tile([0.4, 0.4, 0.6, 0.6], (n, 1)),
        action=np.zeros((n, 4)),
        value=value,
        terminated=terminated,
    )


def write_frames(out: Path, trace: EpisodeTrace) -> None:
    """Two tiny FOV snapshots, as ``run_scenario`` saves them."""
    frames = out / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    for step in (0, 100):
        image = np.zeros((48, 64, 3), dtype=np.uint8)
        cv2.rectangle(image, (20 + step // 10, 15), (40 + step // 10, 30), (0, 0, 255), -1)
        ok, jpeg = cv2.imencode(".jpg", image)
        assert ok
        name = f"{trace.controller}_{trace.scenario}_{step:05d}.jpg"
        (frames / name).write_bytes(jpeg.tobytes())
        trace.frames[step] = name


def all_traces(out: Path) -> dict[str, list[EpisodeTrace]]:
    """ddpg tracks straight 250/400 steps (min 50 %), pid 160/400 (one episode terminated)."""
    ddpg = [
        make_trace("straight", "ddpg", 200, 150, seed=1),
        make_trace("straight", "ddpg", 200, 100, seed=2),
        make_trace("zigzag", "ddpg", 200, 180, seed=3),
        make_trace(ODD_SCENARIO, "ddpg", 150, 150, seed=4),
        make_trace("mixed", "ddpg", MIXED_STEPS, 9000, seed=5),
        make_trace("endurance", "ddpg", 600, 500, seed=6),
    ]
    pid = [
        make_trace("straight", "pid", 200, 100, seed=1),
        make_trace("straight", "pid", 200, 60, flown=120, terminated=True, seed=2),
        make_trace("zigzag", "pid", 200, 120, seed=3),
        make_trace("mixed", "pid", MIXED_STEPS, 4000, seed=5),
        make_trace("endurance", "pid", 600, 300, seed=6),
    ]
    write_frames(out, ddpg[2])
    return {"ddpg": ddpg, "pid": pid}


def write_train_run(path: Path) -> Path:
    path.mkdir()
    episode_fields = ["step", "episode", "env", "scenario", "return", "track", "align"]
    episode_fields += ["penalty", "length", "visible_steps", "value_error", "terminated"]
    with (path / "episodes.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(episode_fields)
        for i in range(30):
            w.writerow([1500 * (i + 1), i, i % 4, "zigzag", -5000 + 150 * i, 0, 0, 0, 1500,
                        1000, 12.5, "False"])  # fmt: skip
    train_fields = ["step", "wall_s", "updates", "critic_loss", "actor_loss", "steps_per_s"]
    train_fields += ["updates_per_s", "noise_sigma", "buffer"]
    with (path / "train.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(train_fields)
        for i in range(10):
            loss = "nan" if i < 2 else 100.0 / i
            w.writerow([5000 * i, i, 100 * i, loss, -1.0, 500, 200, 0.2, 5000 * i])
    return path


def check_png(path: Path) -> None:
    assert path.is_file(), path
    image = cv2.imread(str(path))
    assert image is not None, f"{path} is not a readable image"
    assert image.shape[0] > 200 and image.shape[1] > 300
    assert image.std() > 5, f"{path} looks blank"


def row_of(markdown: str, section: str, first_cell: str) -> list[str]:
    """Cells of the table row starting with ``first_cell`` after heading ``section``."""
    text = markdown[markdown.index(section) :]
    match = re.search(rf"^\| {re.escape(first_cell)} \|.*$", text, re.MULTILINE)
    assert match, f"no row {first_cell!r} after {section!r}"
    return [c.strip() for c in match.group(0).strip("|").split(" | ")]


@pytest.fixture(scope="module")
def full_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval")
    traces = all_traces(out)
    config = EvalConfig(sims=["http://127.0.0.1:1"], compare="pid", out=out)
    metrics = summarise(config, traces)
    train_run = write_train_run(out.parent / f"{out.name}_run")
    report = write_report(out, metrics, traces, train_run)
    assert report == out / "report.md"
    return out


def test_every_figure_is_written(full_report: Path) -> None:
    for name in ALL_FIGURES:
        check_png(full_report / "plots" / f"{name}.png")
    assert "Skipped" not in (full_report / "report.md").read_text()


def test_tables_hold_the_right_numbers(full_report: Path) -> None:
    md = (full_report / "report.md").read_text()
    ddpg = row_of(md, "### ddpg", "straight")
    assert ddpg[:5] == ["straight", "2", "62.5", "50.0", "250 / 400"]
    pid = row_of(md, "### pid", "straight")
    assert pid[:5] == ["straight", "2", "40.0", "30.0", "160 / 400"]
    assert pid[8:] == ["140", "1 / 2"]  # 60 lost + 80 unflown; one episode terminated
    assert row_of(md, "### pid", "zigzag")[2] == "60.0"
    assert row_of(md, "## ddpg vs pid", "straight") == ["straight", "62.5", "40.0", "1.56"]
    assert row_of(md, "## ddpg vs pid", "zigzag") == ["zigzag", "90.0", "60.0", "1.50"]
    assert row_of(md, "## ddpg vs pid", ODD_SCENARIO_MD)[1:] == ["100.0", "—", "—"]
    assert ODD_SCENARIO not in md
    # ddpg sees the mixed-track intruder for the first 9000 steps: segment 2 is 6000–10000
    seg = row_of(md, "## Mixed track segments", "2")
    assert seg[:5] == ["2", "sinusoidal 5 m/s", "6000–10000", "3000", "75.0"]
    assert seg[6:8] == ["0", "0.0"]  # pid lost it at step 4000
    for name in ALL_FIGURES:
        assert f"](plots/{name}.png)" in md


def test_html_has_every_figure_and_escapes_text(full_report: Path) -> None:
    page = (full_report / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert "<style>" in page
    for name in ALL_FIGURES:
        assert f'<img src="plots/{name}.png"' in page
    assert "custom:a&lt;b&amp;c&gt;" in page
    assert ODD_SCENARIO not in page
    assert page.count("<table>") == page.count("</table>") >= 4


def test_missing_data_skips_figures_without_crashing(tmp_path: Path) -> None:
    traces = {"ddpg": [make_trace("straight", "ddpg", 200, 150, seed=1)]}
    # a stale figure of an earlier, fuller report in the same dir must not survive
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "fig10_mixed.png").write_bytes(b"stale")
    metrics = summarise(EvalConfig(sims=["http://127.0.0.1:1"], out=tmp_path), traces)
    report = write_report(tmp_path, metrics, traces, None)
    md = report.read_text()
    present = {"fig5_eval_reward_value_error", "fig8_errors", "fig9_scenario_reward"}
    for name in ALL_FIGURES:
        path = tmp_path / "plots" / f"{name}.png"
        if name in present:
            check_png(path)
        else:
            assert not path.exists(), name
            assert f"](plots/{name}.png)" not in md
    assert md.count("> Skipped:") == len(ALL_FIGURES) - len(present) + 2  # + comparison, mixed
    assert "no training run given" in md
    assert "no mixed-track episode evaluated" in md
    assert row_of(md, "### ddpg", "straight")[2] == "75.0"
    assert "vs" not in md
    page = (tmp_path / "report.html").read_text()
    assert page.count("<img ") == len(present)


def test_a_train_run_without_csvs_is_a_note(tmp_path: Path) -> None:
    traces = {"pid": [make_trace("zigzag", "pid", 100, 100)]}
    metrics = summarise(EvalConfig(sims=["http://127.0.0.1:1"], policy="pid"), traces)
    md = write_report(tmp_path, metrics, traces, tmp_path / "nowhere").read_text()
    assert "no episodes.csv or train.csv" in md
    check_png(tmp_path / "plots" / "fig5_eval_reward_value_error.png")  # no Q: a note inside


def test_moving_average_is_trailing() -> None:
    np.testing.assert_allclose(moving_average(np.array([0.0, 2, 4, 6]), 2), [0, 1, 3, 5])
    assert len(moving_average(np.array([]), 5)) == 0
    np.testing.assert_allclose(moving_average(np.array([1.0, 3.0]), 10), [1, 2])


def test_detector_mode_reports_both_detection_rates(tmp_path: Path) -> None:
    """Against the hull box (SPEC §2) and against the drone's own pixels, per scenario."""
    trace = make_trace("straight", "ddpg", 4, 4, seed=1)
    trace.box = np.tile([0.10, 0.10, 0.13, 0.13], (4, 1))
    trace.true_box = np.tile([0.09, 0.09, 0.14, 0.14], (4, 1))  # a pixel wider: IoU 0.36
    trace.drone_box = np.array([[0.10, 0.10, 0.13, 0.13]] * 3 + [[0.5, 0.5, 0.53, 0.53]])
    config = EvalConfig(
        sims=["http://127.0.0.1:1"], obs="detector", detector="http://127.0.0.1:2", out=tmp_path
    )
    traces = {"ddpg": [trace]}
    md = write_report(tmp_path, summarise(config, traces), traces, None).read_text()
    assert "detection rate % (hull / drone's pixels)" in md
    assert row_of(md, "### ddpg", "straight")[-1] == "0.0 / 75.0"


def test_oracle_mode_reports_no_detection_rate(full_report: Path) -> None:
    assert "detection rate" not in (full_report / "report.md").read_text()
