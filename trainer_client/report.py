"""The evaluation report: the paper's figures 4-11 as PNGs, plus ``report.md`` and ``report.html``.

Input is what ``evaluate`` already holds in memory: the ``metrics.json`` dict, the
per-step traces and, optionally, a training run dir. Each figure is drawn only from
data that is present; a missing piece (no comparison controller, no training run,
no mixed track) becomes a note in the report, never an error, because a partial
evaluation (one scenario, one controller) is the common case while developing.

Plots use matplotlib's object API on an Agg canvas, never ``pyplot``, so the
calling process's global backend and figure registry stay untouched.

The Markdown and the HTML are rendered from one list of blocks, so both always
say the same thing.
"""

from __future__ import annotations

import csv
import html
import itertools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shared_schemas.config import TRAINING_SCENARIOS
from trainer_client.evaluate import FRAME_SCENARIO
from trainer_client.metrics import EpisodeTrace, mixed_segments

TITLE = "Chaser evaluation report"
LONG_TRACKS = ("mixed", "endurance")
"""One-episode tracks whose total reward is not comparable with a 1500-step episode's."""
PREFERRED_CONTROLLER = "ddpg"
CONTROLLER_COLOURS = {"ddpg": "tab:blue", "ddpg+pid": "tab:blue", "pid": "tab:orange"}
OTHER_COLOURS = ("tab:green", "tab:red", "tab:purple", "tab:brown")
DPI = 100


# --------------------------------------------------------------------------- data


class NoData(Exception):
    """A figure's data is absent; the message says what is missing and goes into the report."""


@dataclass(frozen=True)
class ReportData:
    """Everything a figure or table may draw from, in one place."""

    out: Path
    metrics: dict[str, Any]
    traces: dict[str, list[EpisodeTrace]]
    train_run: Path | None

    @property
    def controllers(self) -> list[str]:
        """Controller names in evaluation order: the policy first, the comparison second."""
        return list(self.metrics.get("controllers", {}))

    def entry(self, controller: str) -> dict[str, Any]:
        return dict(self.metrics["controllers"][controller])

    def scenarios(self) -> list[str]:
        """Every scenario any controller flew, in the paper's order."""
        names = {s for c in self.controllers for s in self.entry(c).get("scenarios", {})}
        return sorted(names, key=_scenario_key)

    def episodes(self, controller: str, long_tracks: bool = True) -> list[dict[str, Any]]:
        episodes = list(self.entry(controller).get("episodes", []))
        if long_tracks:
            return episodes
        return [e for e in episodes if e["scenario"] not in LONG_TRACKS]

    def segments(self) -> dict[str, list[dict[str, Any]]]:
        """Mixed-track segments per controller, for those that flew the mixed track."""
        per = {c: self.entry(c).get("mixed_segments") or [] for c in self.controllers}
        return {c: list(s) for c, s in per.items() if s}

    def traces_of(self, scenario: str) -> list[EpisodeTrace]:
        """Traces of one scenario, the preferred controller's first."""
        names = sorted(self.traces, key=lambda n: not n.startswith(PREFERRED_CONTROLLER))
        return [t for n in names for t in self.traces[n] if t.scenario == scenario]


def _scenario_key(name: str) -> tuple[int, str]:
    order = [s.value for s in TRAINING_SCENARIOS]
    if name in order:
        return order.index(name), ""
    rank = {"mixed": 2, "endurance": 3}.get(name, 1)  # custom:* between named and long
    return len(order) + rank, name


def _plain(text: str) -> str:
    """Text for a matplotlib label: a ``$`` in a custom scenario's name is not mathtext."""
    return text.replace("$", r"\$")


def _colour(controller: str, index: int) -> str:
    return CONTROLLER_COLOURS.get(controller, OTHER_COLOURS[index % len(OTHER_COLOURS)])


def _read_csv(path: Path, columns: Iterable[str]) -> dict[str, np.ndarray] | None:
    """Numeric columns of a run CSV (unparseable cells → NaN); None when absent or empty."""
    if not path.is_file():
        return None
    wanted = tuple(columns)
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or any(c not in rows[0] for c in wanted):
        return None
    return {c: np.array([_float(r.get(c)) for r in rows]) for c in wanted}


def _float(text: str | None) -> float:
    try:
        return float(text) if text is not None else math.nan
    except ValueError:
        return math.nan


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` samples, same length as the input (short at the start).

    Trailing rather than centred so a curve never shows a change before it happened.
    """
    y = np.asarray(values, dtype=np.float64)
    if len(y) == 0:
        return y
    window = max(1, min(window, len(y)))
    sums = np.cumsum(np.concatenate([[0.0], y]))
    idx = np.arange(1, len(y) + 1)
    start = np.maximum(0, idx - window)
    return (sums[idx] - sums[start]) / (idx - start)


def _smoothing_window(n: int) -> int:
    return max(1, min(500, n // 50))


# ------------------------------------------------------------------------ figures


@dataclass(frozen=True)
class Plot:
    """One of the paper's figures: the file it goes to and how to draw it."""

    name: str
    caption: str
    draw: Callable[[ReportData], Figure]


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def draw_training(data: ReportData) -> Figure:
    """Fig. 4: learning curves, so a reader can see the policy converged before trusting it."""
    if data.train_run is None:
        raise NoData("no training run given (pass the run dir as train_run)")
    episodes = _read_csv(data.train_run / "episodes.csv", ("step", "return"))
    train = _read_csv(data.train_run / "train.csv", ("step", "critic_loss"))
    if episodes is None and train is None:
        raise NoData(f"no episodes.csv or train.csv with data in {data.train_run}")
    fig = _figure(9, 6)
    ax_return, ax_loss = fig.subplots(2, 1, sharex=True)
    if episodes is not None:
        order = np.argsort(episodes["step"], kind="stable")
        step, ret = episodes["step"][order], episodes["return"][order]
        window = max(1, min(100, len(ret) // 10))
        ax_return.plot(step, ret, ".", ms=3, alpha=0.35, color="tab:blue", label="episode")
        ax_return.plot(
            step, moving_average(ret, window), color="tab:blue", label=f"mean of {window}"
        )
        ax_return.legend(loc="lower right")
    else:
        _empty(ax_return, "no episodes.csv")
    ax_return.set_ylabel("episode return")
    ax_return.set_title("Training (Fig. 4)")
    if train is not None and np.isfinite(train["critic_loss"]).any():
        ok = np.isfinite(train["critic_loss"])
        loss = train["critic_loss"][ok]
        ax_loss.plot(train["step"][ok], loss, color="tab:red")
        if (loss > 0).all():
            ax_loss.set_yscale("log")
    else:
        _empty(ax_loss, "no critic loss logged yet")
    ax_loss.set_ylabel("critic loss")
    ax_loss.set_xlabel("environment step")
    return fig


def _empty(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="grey")


def draw_eval_reward(data: ReportData) -> Figure:
    """Fig. 5: reward and value error per evaluation episode, to compare controllers at a glance.

    Episode k of a scenario meets the same intruder for every controller, so each
    (scenario, k) gets one x position shared by all controllers.
    """
    per = {c: data.episodes(c, long_tracks=False) for c in data.controllers}
    if not any(per.values()):
        raise NoData("no evaluation episodes on the named scenarios")
    slots = _episode_slots(per)
    fig = _figure(10, 6)
    ax_reward, ax_error = fig.subplots(2, 1, sharex=True)
    any_error = False
    for i, (name, episodes) in enumerate(per.items()):
        x = [slots[key] for key in _episode_keys(episodes)]
        colour = _colour(name, i)
        rewards = [e["total_reward"] for e in episodes]
        ax_reward.plot(x, rewards, "o-", ms=3, color=colour, label=name)
        errors = [np.nan if e["value_error"] is None else e["value_error"] for e in episodes]
        if np.isfinite(errors).any():
            any_error = True
            ax_error.plot(x, errors, "o-", ms=3, color=colour, label=name)
    ax_reward.set_ylabel("total reward")
    ax_reward.set_title("Evaluation episodes (Fig. 5)")
    ax_reward.legend()
    if any_error:
        ax_error.legend()
    else:
        _empty(ax_error, "no Q values (no learned critic evaluated)")
    ax_error.set_ylabel("mean |return − Q|")
    _scenario_ticks((ax_reward, ax_error), slots)
    return fig


def _episode_keys(episodes: list[dict[str, Any]]) -> list[tuple[str, int]]:
    """(scenario, k) for the k-th episode of its scenario, in the list's order."""
    seen: dict[str, int] = {}
    keys = []
    for e in episodes:
        k = seen.get(e["scenario"], 0)
        seen[e["scenario"]] = k + 1
        keys.append((e["scenario"], k))
    return keys


def _episode_slots(per: dict[str, list[dict[str, Any]]]) -> dict[tuple[str, int], int]:
    """An x position (from 1) per (scenario, k) any controller flew, scenarios in paper order."""
    keys = {key for episodes in per.values() for key in _episode_keys(episodes)}
    ordered = sorted(keys, key=lambda key: (_scenario_key(key[0]), key[1]))
    return {key: i + 1 for i, key in enumerate(ordered)}


def _scenario_ticks(axes: tuple[Axes, ...], slots: dict[tuple[str, int], int]) -> None:
    """Label episode-index axes by scenario so a reader can tell which episodes are which."""
    ticks: list[float] = []
    labels: list[str] = []
    for scenario, group in itertools.groupby(slots.items(), key=lambda item: item[0][0]):
        xs = [x for _, x in group]
        ticks.append((xs[0] + xs[-1]) / 2)
        labels.append(scenario)
        if xs[-1] < len(slots):
            for ax in axes:
                ax.axvline(xs[-1] + 0.5, color="grey", lw=0.5, alpha=0.5)
    axes[-1].set_xticks(ticks, [_plain(t) for t in labels], rotation=30, ha="right")
    axes[-1].set_xlabel("evaluation episode")


def _frames_trace(data: ReportData) -> EpisodeTrace:
    """The episode with FOV snapshots on disk, preferably the policy's zig-zag (Fig. 6)."""
    frames_dir = data.out / "frames"
    candidates = [
        t
        for t in data.traces_of(FRAME_SCENARIO) + [t for ts in data.traces.values() for t in ts]
        if t.steps and t.frames and any((frames_dir / f).is_file() for f in t.frames.values())
    ]
    if not candidates:
        raise NoData("no episode has FOV snapshots in frames/")
    return candidates[0]


def _frame_index(trace: EpisodeTrace, step: int) -> int:
    """Trace row shown by the snapshot taken before action ``step``: the result of ``step-1``."""
    return min(max(step - 1, 0), trace.steps - 1)


def draw_episode(data: ReportData) -> Figure:
    """Fig. 6: what the chaser saw along one flight, tied to where it was."""
    import matplotlib.image as mpimg

    trace = _frames_trace(data)
    shots = [
        (step, data.out / "frames" / name)
        for step, name in sorted(trace.frames.items())
        if (data.out / "frames" / name).is_file()
    ]
    cols = min(4, len(shots))
    rows = math.ceil(len(shots) / cols)
    fig = _figure(3 * cols + 1, 2.4 * rows + 5)
    grid = fig.add_gridspec(rows + 2, cols)
    for k, (step, path) in enumerate(shots):
        ax = fig.add_subplot(grid[k // cols, k % cols])
        ax.imshow(mpimg.imread(str(path)))
        i = _frame_index(trace, step)
        ax.set_title(
            f"{k + 1}: step {step}\ntrack {trace.track[i]:.0f}, align {trace.align[i]:.0f}",
            fontsize=8,
        )
        ax.set_axis_off()
    ax_xy = fig.add_subplot(grid[rows:, :])
    ax_xy.plot(
        trace.intruder_xyz[:, 0], trace.intruder_xyz[:, 1], color="tab:red", label="intruder"
    )
    ax_xy.plot(trace.chaser_xyz[:, 0], trace.chaser_xyz[:, 1], color="tab:blue", label="chaser")
    for k, (step, _) in enumerate(shots):
        i = _frame_index(trace, step)
        for xyz, colour in ((trace.chaser_xyz, "tab:blue"), (trace.intruder_xyz, "tab:red")):
            ax_xy.plot(xyz[i, 0], xyz[i, 1], "o", ms=9, mfc="white", mec=colour)
            ax_xy.annotate(str(k + 1), (xyz[i, 0], xyz[i, 1]), ha="center", va="center", fontsize=7)
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x (m)")
    ax_xy.set_ylabel("y (m)")
    ax_xy.legend()
    ax_xy.set_title(_plain(f"{trace.controller} on {trace.scenario}, seed {trace.seed} (Fig. 6)"))
    return fig


def draw_endurance(data: ReportData) -> Figure:
    """Fig. 7: the reward terms over a 30 000-step flight, to show tracking does not decay."""
    traces = data.traces_of("endurance")
    if not traces:
        raise NoData("no endurance episode evaluated")
    fig = _figure(10, 7)
    axes = fig.subplots(3, 1, sharex=True)
    panels = (("align", "align reward"), ("reward", "total reward"), ("track", "track reward"))
    summary = []
    for i, trace in enumerate(traces):
        colour = _colour(trace.controller, i)
        window = _smoothing_window(trace.steps)
        for ax, (field, label) in zip(axes, panels, strict=True):
            values = np.asarray(getattr(trace, field), dtype=np.float64)
            ax.plot(values, color=colour, lw=0.4, alpha=0.25)
            ax.plot(moving_average(values, window), color=colour, label=trace.controller)
            ax.set_ylabel(label)
        summary.append(
            f"{trace.controller}: trajectory error {_mean(trace.trajectory_error):.2f} m, "
            f"distance {_mean(trace.distance):.2f} m"
        )
    axes[0].legend(loc="lower right")
    axes[0].set_title("Endurance (Fig. 7) - " + "; ".join(summary), fontsize=9)
    axes[-1].set_xlabel("step")
    return fig


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def _grouped_bars(ax: Axes, groups: list[str], series: dict[str, list[float]], ylabel: str) -> None:
    """Bars per group, one per series side by side (NaN: no bar)."""
    width = 0.8 / max(1, len(series))
    x = np.arange(len(groups))
    for i, (name, values) in enumerate(series.items()):
        offset = (i - (len(series) - 1) / 2) * width
        ax.bar(x + offset, values, width, color=_colour(name, i), label=name)
    ax.set_xticks(x, [_plain(g) for g in groups], rotation=30, ha="right")
    ax.set_ylabel(ylabel)
    ax.legend()


def draw_errors(data: ReportData) -> Figure:
    """Fig. 8: how far each controller stays from the intruder and from its path."""
    scenarios = data.scenarios()
    if not scenarios:
        raise NoData("no scenario metrics")
    fig = _figure(10, 6)
    ax_traj, ax_dist = fig.subplots(2, 1, sharex=True)
    for ax, key, label in (
        (ax_traj, "mean_trajectory_error_m", "mean trajectory error (m)"),
        (ax_dist, "mean_distance_m", "mean distance (m)"),
    ):
        series = {
            c: _per_scenario(data.entry(c)["scenarios"], scenarios, key) for c in data.controllers
        }
        _grouped_bars(ax, scenarios, series, label)
    ax_traj.set_title("Errors per scenario (Fig. 8)")
    return fig


def _per_scenario(by_scenario: dict[str, Any], scenarios: list[str], key: str) -> list[float]:
    """A ScenarioMetrics field per scenario, NaN where this controller did not fly it."""
    return [float(by_scenario[s][key]) if s in by_scenario else math.nan for s in scenarios]


def draw_scenario_reward(data: ReportData) -> Figure:
    """Fig. 9: the spread of episode rewards per scenario, not only the mean."""
    per = {c: data.episodes(c, long_tracks=False) for c in data.controllers}
    scenarios = sorted({e["scenario"] for es in per.values() for e in es}, key=_scenario_key)
    if not scenarios:
        raise NoData("no evaluation episodes on the named scenarios")
    fig = _figure(10, 4.5)
    ax = fig.subplots()
    width = 0.8 / len(per)
    rng = np.random.default_rng(0)  # fixed jitter: the same report from the same data
    for i, (name, episodes) in enumerate(per.items()):
        colour = _colour(name, i)
        offset = (i - (len(per) - 1) / 2) * width
        label: str | None = name  # one legend entry per controller
        for j, scenario in enumerate(scenarios):
            values = [e["total_reward"] for e in episodes if e["scenario"] == scenario]
            if not values:
                continue
            box = ax.boxplot(
                [values],
                positions=[j + offset],
                widths=width * 0.8,
                patch_artist=True,
                showfliers=False,
                medianprops={"color": "black"},
            )
            for patch in box["boxes"]:
                patch.set(facecolor=colour, alpha=0.3)
            jitter = rng.uniform(-width / 4, width / 4, len(values))
            ax.plot(j + offset + jitter, values, "o", ms=3, color=colour, label=label)
            label = None
    ax.set_xticks(
        np.arange(len(scenarios)), [_plain(s) for s in scenarios], rotation=30, ha="right"
    )
    ax.set_xlim(-0.6, len(scenarios) - 0.4)
    ax.set_ylabel("total reward per episode")
    ax.set_title("Reward per scenario (Fig. 9)")
    ax.legend()
    return fig


def _shade_segments(ax: Axes, trace: EpisodeTrace) -> None:
    """Grey bands and labels for the mixed track's segments, so curves read against them."""
    for seg in mixed_segments(trace):
        if seg.segment % 2 == 0:
            ax.axvspan(seg.start_step, seg.end_step, color="grey", alpha=0.12, lw=0)
        ax.text(
            (seg.start_step + seg.end_step) / 2,
            1.0,
            seg.behaviour,
            ha="center",
            va="bottom",
            fontsize=7,
            transform=ax.get_xaxis_transform(),
        )


def draw_mixed(data: ReportData) -> Figure:
    """Fig. 10: reward along the mixed track, to see which behaviour costs each controller."""
    traces = data.traces_of("mixed")
    if not traces:
        raise NoData("no mixed-track episode evaluated")
    fig = _figure(11, 4.5)
    ax = fig.subplots()
    for i, trace in enumerate(traces):
        window = _smoothing_window(trace.steps)
        ax.plot(
            moving_average(trace.reward, window),
            color=_colour(trace.controller, i),
            label=f"{trace.controller} (mean of {window})",
        )
    _shade_segments(ax, traces[0])
    ax.set_xlim(0, max(t.planned_steps for t in traces))
    ax.set_xlabel("step")
    ax.set_ylabel("reward per step")
    ax.set_title("Mixed track (Fig. 10)", pad=14)
    ax.legend(loc="lower left")
    return fig


def draw_segments(data: ReportData) -> Figure:
    """Fig. 11: tracking time per mixed segment against the segment's length."""
    per = data.segments()
    if not per:
        raise NoData("no mixed-track segments in the metrics")
    first = next(iter(per.values()))
    labels = [f"{s['segment']}: {s['behaviour']}" for s in first]
    lengths = [s["end_step"] - s["start_step"] for s in first]
    fig = _figure(10, 4.5)
    ax = fig.subplots()
    x = np.arange(len(labels))
    ax.bar(x, lengths, 0.9, facecolor="none", edgecolor="black", ls="--", label="segment length")
    _grouped_bars(
        ax, labels, {c: [float(s["ttt"]) for s in segs] for c, segs in per.items()}, "TTT (steps)"
    )
    ax.set_title("Total tracking time per mixed segment (Fig. 11)")
    return fig


PLOTS: tuple[Plot, ...] = (
    Plot("fig4_training", "Training return (raw and moving mean) and critic loss", draw_training),
    Plot(
        "fig5_eval_reward_value_error",
        "Total reward and mean |return − Q| per evaluation episode (mixed/endurance left out)",
        draw_eval_reward,
    ),
    Plot("fig6_episode", "One episode: FOV snapshots and the x-y trajectories", draw_episode),
    Plot("fig7_endurance", "Endurance run: align, total and track reward per step", draw_endurance),
    Plot("fig8_errors", "Mean trajectory error and mean distance per scenario", draw_errors),
    Plot("fig9_scenario_reward", "Total reward per episode and scenario", draw_scenario_reward),
    Plot("fig10_mixed", "Reward per step over the mixed track", draw_mixed),
    Plot("fig11_ttt_segments", "TTT per mixed-track segment", draw_segments),
)


# ------------------------------------------------------------------------ document


@dataclass(frozen=True)
class Heading:
    level: int
    text: str


@dataclass(frozen=True)
class Para:
    text: str
    note: bool = False


@dataclass(frozen=True)
class Table:
    headers: list[str]
    rows: list[list[str]]


@dataclass(frozen=True)
class Image:
    path: str  # relative to the report
    caption: str


Block = Heading | Para | Table | Image


def _render(plot: Plot, data: ReportData) -> list[Block]:
    """Draw one figure to ``plots/``, or say why not (and remove a stale PNG of a past run)."""
    path = data.out / "plots" / f"{plot.name}.png"
    heading = Heading(3, f"{plot.name}: {plot.caption}")
    try:
        fig = plot.draw(data)
    except NoData as exc:
        path.unlink(missing_ok=True)
        return [heading, Para(f"Skipped: {exc}.", note=True)]
    fig.savefig(path)
    return [heading, Image(f"plots/{path.name}", plot.caption)]


def _pct(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.1f}"


def _num(value: float | None, digits: int = 2) -> str:
    return "—" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


CONFIG_KEYS = ("policy", "compare", "obs", "scenarios", "episodes", "seed", "gamma", "sims")


def _config_table(data: ReportData) -> Table:
    """The settings that decide what the numbers mean, with the training run actually used."""
    config = {**data.metrics.get("config", {}), "train_run": data.train_run}
    rows = []
    for key in (*CONFIG_KEYS, "train_run"):
        if key in config:
            value = config[key]
            text = ", ".join(map(str, value)) if isinstance(value, list) else str(value)
            rows.append([key, text])
    return Table(["setting", "value"], rows)


def _planned(data: ReportData, controller: str, scenario: str) -> int | None:
    episodes = [e for e in data.episodes(controller) if e["scenario"] == scenario]
    return sum(int(e["planned_steps"]) for e in episodes) if episodes else None


def _results_table(data: ReportData, controller: str) -> Table:
    """One row per scenario: the paper's §5.4 numbers and the spread that qualifies them."""
    headers = [
        "scenario",
        "episodes",
        "tracking accuracy %",
        "min %",
        "TTT / planned steps",
        "reward mean ± std",
        "distance m",
        "trajectory error m",
        "longest lost streak",
        "terminated",
    ]
    # Under the detector, how often its box matched: against the hull box (SPEC §2) and
    # against the drone's own pixels (what its labels and model card use).
    detector = data.metrics.get("config", {}).get("obs") == "detector"
    if detector:
        headers.append("detection rate % (hull / drone's pixels)")
    by_scenario = data.entry(controller).get("scenarios", {})
    rows = []
    for name in sorted(by_scenario, key=_scenario_key):
        s = by_scenario[name]
        planned = _planned(data, controller, name)
        rows.append(
            [
                name,
                str(s["episodes"]),
                _pct(s["tracking_accuracy"]),
                _pct(s["min_tracking_accuracy"]),
                f"{s['ttt']} / {planned if planned is not None else s['steps']}",
                f"{s['mean_total_reward']:.1f} ± {s['std_total_reward']:.1f}",
                _num(s["mean_distance_m"]),
                _num(s["mean_trajectory_error_m"]),
                str(s["longest_lost_streak"]),
                f"{s['terminated_episodes']} / {s['episodes']}",
            ]
        )
        if detector:
            rates = (s.get("detection_rate"), s.get("drone_detection_rate"))
            rows[-1].append(" / ".join(_pct(r) for r in rates))
    return Table(headers, rows)


def _comparison_table(data: ReportData, first: str, second: str) -> Table:
    """Tracking accuracy side by side, with the ratio the paper's claim rests on."""
    rows = []
    a_all, b_all = data.entry(first)["scenarios"], data.entry(second)["scenarios"]
    for name in data.scenarios():
        a = a_all.get(name, {}).get("tracking_accuracy")
        b = b_all.get(name, {}).get("tracking_accuracy")
        ratio = "—" if a is None or b is None or b == 0 else f"{a / b:.2f}"
        rows.append([name, _pct(a), _pct(b), ratio])
    return Table(["scenario", f"{first} %", f"{second} %", f"{first} / {second}"], rows)


def _segments_table(data: ReportData) -> Table | None:
    per = data.segments()
    if not per:
        return None
    first = next(iter(per.values()))
    headers = ["segment", "behaviour", "steps"]
    for c in per:
        headers += [f"{c} TTT", f"{c} accuracy %", f"{c} mean reward"]
    rows = []
    for i, seg in enumerate(first):
        row = [str(seg["segment"]), seg["behaviour"], f"{seg['start_step']}–{seg['end_step']}"]
        for segs in per.values():
            s = segs[i]
            row += [str(s["ttt"]), _pct(s["tracking_accuracy"]), _num(s["mean_reward"], 1)]
        rows.append(row)
    return Table(headers, rows)


def _document(data: ReportData, figures: list[Block]) -> list[Block]:
    controllers = data.controllers
    blocks: list[Block] = [
        Heading(1, TITLE),
        Para(
            f"Controllers: {', '.join(controllers) or 'none'}. Tracking accuracy is TTT over "
            "the planned steps; steps an episode did not fly (it lost the intruder) count as "
            "not tracked. Distances are means over the steps flown."
        ),
        Heading(2, "Configuration"),
        _config_table(data),
        Heading(2, "Results per scenario"),
    ]
    for c in controllers:
        blocks += [Heading(3, c), _results_table(data, c)]
    if len(controllers) >= 2:
        a, b = sorted(controllers[:2], key=lambda n: not n.startswith(PREFERRED_CONTROLLER))
        blocks += [Heading(2, f"{a} vs {b}: tracking accuracy"), _comparison_table(data, a, b)]
    else:
        blocks += [
            Heading(2, "Comparison"),
            Para("Skipped: only one controller evaluated (add a comparison, e.g. pid).", note=True),
        ]
    blocks.append(Heading(2, "Mixed track segments"))
    segments = _segments_table(data)
    blocks.append(segments if segments else Para("Skipped: no mixed track evaluated.", note=True))
    blocks.append(Heading(2, "Figures"))
    return blocks + figures


def to_markdown(blocks: list[Block]) -> str:
    out: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            out.append("#" * b.level + " " + _md(b.text))
        elif isinstance(b, Para):
            out.append(f"> {_md(b.text)}" if b.note else _md(b.text))
        elif isinstance(b, Table):
            out.append(_md_row(b.headers))
            out.append(_md_row(["---"] * len(b.headers)))
            out.extend(_md_row(r) for r in b.rows)
        else:
            out.append(f"![{_md(b.caption)}]({b.path})")
        out.append("")
    return "\n".join(out)


def _md_row(cells: list[str]) -> str:
    return "| " + " | ".join(_md(c).replace("|", "\\|") for c in cells) + " |"


def _md(text: str) -> str:
    """Backslash-escape what a Markdown renderer would read as inline HTML."""
    return text.replace("\\", "\\\\").replace("<", "\\<").replace(">", "\\>")


CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em;
       color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f0f0f0; }
.note { color: #777; font-style: italic; }
figure { margin: 1em 0 2em; }
img { max-width: 100%; }
"""


def to_html(blocks: list[Block], title: str) -> str:
    e = html.escape
    body: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            body.append(f"<h{b.level}>{e(b.text)}</h{b.level}>")
        elif isinstance(b, Para):
            body.append(f'<p class="note">{e(b.text)}</p>' if b.note else f"<p>{e(b.text)}</p>")
        elif isinstance(b, Table):
            head = "".join(f"<th>{e(h)}</th>" for h in b.headers)
            rows = "".join(
                "<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in b.rows
            )
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        else:
            body.append(
                f'<figure><img src="{e(b.path)}" alt="{e(b.caption)}">'
                f"<figcaption>{e(b.caption)}</figcaption></figure>"
            )
    return (
        f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{e(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def write_report(
    out: Path,
    metrics: dict[str, Any],
    traces: dict[str, list[EpisodeTrace]],
    train_run: Path | None,
) -> Path:
    """Write ``plots/*.png``, ``report.md`` and ``report.html`` under ``out``; return report.md."""
    data = ReportData(Path(out), metrics, traces, Path(train_run) if train_run else None)
    (data.out / "plots").mkdir(parents=True, exist_ok=True)
    figures = [block for plot in PLOTS for block in _render(plot, data)]
    blocks = _document(data, figures)
    md = data.out / "report.md"
    md.write_text(to_markdown(blocks), encoding="utf-8")
    (data.out / "report.html").write_text(to_html(blocks, TITLE), encoding="utf-8")
    return md
