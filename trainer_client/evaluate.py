"""``chaser eval``: fly controllers on the paper's scenarios without learning, and measure.

Every controller meets the same intruders: episode k of a scenario has the same
seed for the policy and for the PID (the vector env's ``lanes``), and all of them
fly at once, one batched request per server per step. Evaluation episodes are
seeded by hashing ``EVAL_SEED`` with (scenario × 1000 + episode); training hashes
its ``--seed`` with (env slot, episode count). The two meet only if a training run
is given ``--seed 20251213``, so the evaluation episodes were not seen in training.

Scenario specs: a scenario name; ``all`` (the eight named scenarios, then the
mixed track and the endurance run); ``mixed`` (paper §6.5: one 17 500-step
episode); ``endurance`` (§6.5: one 30 000-step ``varying_speed`` episode);
``custom:FILE.json`` (``{"waypoints": [{"t", "x", "y", "z"}, …]}``).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, ValidationError

from shared_schemas.config import (
    MIXED_STEPS,
    TRAINING_SCENARIOS,
    EnvConfig,
    ScenarioName,
    Scenery,
    TrackHysteresis,
    Waypoint,
)
from shared_schemas.sim import StepResult
from trainer_client.metrics import (
    TRACE_ARRAYS,
    TRUTH_ARRAYS,
    EpisodeMetrics,
    EpisodeTrace,
    episode_metrics,
    mixed_segments,
    scenario_metrics,
)
from trainer_client.policy import ActorController, Controller, load_policy
from trainer_client.vector_env import RemoteVectorEnv, episode_seed

log = logging.getLogger(__name__)

EVAL_SEED = 20_251_213
EPISODE_STEPS = 1500
ENDURANCE_STEPS = 30_000
FRAME_COUNT = 8
FRAME_SCENARIO = ScenarioName.ZIGZAG.value  # paper Fig. 6 shows a zig-zag episode


DETECTOR_CAMERA = {"width": 320, "height": 240}
"""The frame size of detector-mode evaluation (field of view and tilt stay the env's):
the paper's 640x480 costs 4x the rendering and detection (about 10 steps/s here), and
at 160x120 a drone 10 m off is about 5 x 1 px; the detector is trained on all three."""


class EvalError(Exception):
    """The evaluation cannot run as asked (bad scenario spec, missing component)."""


class EvalConfig(BaseModel):
    policy: str = Field("shipped", description="policy file or run dir, 'shipped', or 'pid'")
    compare: str | None = Field(None, description="a second controller, e.g. 'pid'")
    sims: list[str] = Field(min_length=1)
    obs: Literal["oracle", "detector"] = "oracle"
    scenery: Scenery = Field(
        "plain", description="the world's look (EnvConfig.scenery); only rendered frames see it"
    )
    detector: str | None = Field(None, description="detector service URL (obs 'detector')")
    track: TrackHysteresis | None = Field(
        None, description="obs 'detector': the envs' detector.track; null: the env's own"
    )
    scenarios: list[str] = ["all"]
    episodes: int = Field(5, ge=1, le=1000, description="episodes per named scenario")
    out: Path = Path("runs/eval")
    seed: int = EVAL_SEED
    frames: bool = Field(True, description="save FOV snapshots of one episode (Fig. 6)")
    train_run: Path | None = Field(None, description="a training run dir, for Fig. 4")
    gamma: float = Field(0.99, description="discount of the value error")
    env: EnvConfig = EnvConfig()


@dataclass
class EvalScenario:
    name: str
    env: EnvConfig
    episodes: int
    options: dict[str, Any]


def resolve_scenarios(config: EvalConfig) -> list[EvalScenario]:
    base = config.env.model_dump()
    base["observation_mode"] = config.obs
    base["scenery"] = config.scenery
    if config.obs == "detector":
        if config.detector is None:
            raise EvalError("observation mode 'detector' needs a detector service URL")
        base["detector"] = {**base["detector"], "url": config.detector}
        if config.track is not None:
            base["detector"]["track"] = config.track.model_dump()
        # The policy's own env config carries its training camera (640x480); its
        # observations are normalised boxes, so only the detector cares about pixels.
        base["camera"] = {**base["camera"], **DETECTOR_CAMERA}

    def env(**fields: Any) -> EnvConfig:
        try:
            return EnvConfig.model_validate({**base, **fields})
        except ValidationError as exc:
            raise EvalError(str(exc)) from exc

    out: list[EvalScenario] = []
    for spec in config.scenarios:
        if spec == "all":
            names = [s.value for s in TRAINING_SCENARIOS] + ["mixed", "endurance"]
        else:
            names = [spec]
        for name in names:
            if name == "mixed":
                out.append(
                    EvalScenario("mixed", env(scenario="mixed", max_steps=MIXED_STEPS), 1, {})
                )
            elif name == "endurance":
                cfg = env(scenario="varying_speed", max_steps=ENDURANCE_STEPS)
                out.append(EvalScenario("endurance", cfg, 1, {}))
            elif name.startswith("custom:"):
                out.append(_custom(name.removeprefix("custom:"), env, config.episodes))
            elif name in {s.value for s in TRAINING_SCENARIOS}:
                cfg = env(scenario=name, max_steps=EPISODE_STEPS)
                out.append(EvalScenario(name, cfg, config.episodes, {}))
            else:
                known = ", ".join([s.value for s in TRAINING_SCENARIOS])
                raise EvalError(
                    f"scenario {name!r}: expected one of {known}, all, mixed, endurance, "
                    "custom:FILE.json"
                )
    return out


def _custom(path: str, env: Any, episodes: int) -> EvalScenario:
    try:
        data = json.loads(Path(path).read_text())
        waypoints = [Waypoint.model_validate(w) for w in data["waypoints"]]
    except (OSError, ValueError, KeyError, TypeError, ValidationError) as exc:
        raise EvalError(f"custom trajectory {path}: {exc}") from exc
    if len(waypoints) < 2:
        raise EvalError(f"custom trajectory {path}: needs at least 2 waypoints")
    steps = max(1, int((waypoints[-1].t - waypoints[0].t) / env().dt))
    cfg: EnvConfig = env(scenario="custom", waypoints=waypoints, max_steps=steps)
    return EvalScenario(f"custom:{Path(path).stem}", cfg, episodes, {})


def load_controller(spec: str, env: EnvConfig) -> Controller:
    """``pid`` (its derivatives and integrals on the env's dt) or a policy file."""
    if spec == "pid":
        from trainer_client.pid import PIDConfig, PIDController

        return PIDController(PIDConfig().model_copy(update={"dt": env.dt}))
    return load_policy(spec)


def policy_and_env(config: EvalConfig) -> tuple[Controller, EvalConfig]:
    """The controller to evaluate, and the config with the env it was trained under
    (camera, limits, history); the policy file is read once.

    The oracle noise stays the evaluation's own (none by default): it is a training
    augmentation (``chaser train --oracle-noise``), and inheriting it would score the
    policy, and the PID beside it, on noisy boxes where the table says oracle.
    """
    if config.policy == "pid":
        return load_controller("pid", config.env), config
    policy = load_policy(config.policy)
    trained = policy.meta.get("env")
    if trained:
        env = EnvConfig.model_validate(trained)
        env = env.model_copy(update={"oracle_noise": config.env.oracle_noise})
        config = config.model_copy(update={"env": env})
    return policy, config


_COLUMN_WIDTHS = {"chaser_xyz": 3, "intruder_xyz": 3, "box": 4, "action": 4}
_COLUMN_WIDTHS |= dict.fromkeys(TRUTH_ARRAYS, 4)
"""Values per step of the recorder's vector columns (the rest hold one)."""


@dataclass
class _Recorder:
    """Per-step lists of one episode, turned into an ``EpisodeTrace`` at its end."""

    columns: dict[str, list[Any]]

    @classmethod
    def new(cls) -> _Recorder:
        return cls({name: [] for name in (*TRACE_ARRAYS, *TRUTH_ARRAYS)})

    def add(self, result: StepResult, action: np.ndarray, value: float) -> None:
        c, info, terms, obs = self.columns, result.info, result.reward_terms, result.observation
        c["reward"].append(result.reward)
        c["track"].append(terms.track)
        c["align"].append(terms.align)
        c["penalty"].append(terms.penalty)
        c["visible"].append(info.visible)
        c["distance"].append(info.distance_m)
        c["trajectory_error"].append(info.trajectory_error_m)
        c["chaser_xyz"].append(info.chaser.position)
        c["intruder_xyz"].append(info.intruder.position)
        c["chaser_yaw"].append(info.chaser.rpy[2])
        c["box"].append((obs.x_low, obs.y_low, obs.x_high, obs.y_high))
        for name in TRUTH_ARRAYS:  # StepInfo's boxes of the same names
            t = getattr(info, name)
            c[name].append((t.x_low, t.y_low, t.x_high, t.y_high) if t else (np.nan,) * 4)
        c["action"].append(action)
        c["value"].append(value)

    def array(self, name: str) -> np.ndarray:
        dtype = bool if name == "visible" else np.float64
        width = _COLUMN_WIDTHS.get(name)
        values = np.asarray(self.columns[name], dtype=dtype)
        return values.reshape(-1, width) if width else values

    def trace(self, scenario: str, seed: int, controller: str, planned: int) -> EpisodeTrace:
        a = self.array
        return EpisodeTrace(
            scenario=scenario,
            seed=seed,
            controller=controller,
            planned_steps=planned,
            reward=a("reward"),
            track=a("track"),
            align=a("align"),
            penalty=a("penalty"),
            visible=a("visible"),
            distance=a("distance"),
            trajectory_error=a("trajectory_error"),
            chaser_xyz=a("chaser_xyz"),
            intruder_xyz=a("intruder_xyz"),
            chaser_yaw=a("chaser_yaw"),
            box=a("box"),
            action=a("action"),
            value=a("value"),
            true_box=a("true_box"),
            drone_box=a("drone_box"),
        )


def run_scenario(
    urls: list[str],
    scenario: EvalScenario,
    lane_base: int,
    controllers: list[Controller],
    seed: int,
    frames_dir: Path | None = None,
) -> dict[str, list[EpisodeTrace]]:
    """Every controller flies ``scenario.episodes`` episodes, all at once."""
    k = scenario.episodes
    n = len(controllers) * k
    lanes = [lane_base + e for _ in controllers for e in range(k)]
    owner = [c for c in range(len(controllers)) for _ in range(k)]
    vec = RemoteVectorEnv(urls, n, scenario.env, seed=seed, autoreset=False, lanes=lanes)
    try:
        states, _ = vec.reset(options=scenario.options)
        for c in controllers:
            for e in range(k):
                c.reset(e)
        recorders = [_Recorder.new() for _ in range(n)]
        done: list[EpisodeTrace | None] = [None] * n
        planned = scenario.env.max_steps
        snap_at = {round(j * planned / FRAME_COUNT) for j in range(FRAME_COUNT)}
        frames: dict[int, dict[int, str]] = {c: {} for c in range(len(controllers))}
        step = 0
        while vec.active.any():
            actions = np.zeros((n, 4))
            values = np.full(n, np.nan)
            for ci, c in enumerate(controllers):
                rows = slice(ci * k, (ci + 1) * k)
                actions[rows] = c.act(states[rows])
                v = c.value(states[rows], actions[rows])
                if v is not None:
                    values[rows] = v
            if frames_dir is not None and step in snap_at:
                for ci, c in enumerate(controllers):
                    if vec.active[ci * k]:
                        name = f"{c.name}_{scenario.name}_{step:05d}.jpg"
                        (frames_dir / name).write_bytes(vec.render(ci * k, fmt="jpeg"))
                        frames[ci][step] = name
            states, _, terminated, truncated, infos = vec.step(actions)
            if infos["lost"].any():
                # The vector env moved the env and started a new episode: this one
                # cannot be finished, and a restarted one would not meet the same
                # intruder as its counterpart. A measurement fails loudly instead.
                events = "; ".join(str(e) for e in vec.events)
                raise EvalError(f"a sim server failed during {scenario.name}: {events}")
            step += 1
            for i in np.flatnonzero(infos["active"]):
                result = vec.results[i]
                assert isinstance(result, StepResult)
                recorders[i].add(result, actions[i], float(values[i]))
                if terminated[i] or truncated[i]:
                    c = controllers[owner[i]]
                    seed_i = episode_seed(seed, lanes[i], 0)
                    trace = recorders[i].trace(scenario.name, seed_i, c.name, planned)
                    trace.terminated = bool(terminated[i])
                    trace.value_offset = getattr(c, "value_offset", 0.0)
                    if truncated[i] and not terminated[i]:
                        trace.tail_value = _tail_value(c, infos["final_obs"][i])
                    if i % k == 0:
                        trace.frames = frames[owner[i]]
                    done[i] = trace
    finally:
        vec.close()
    out: dict[str, list[EpisodeTrace]] = {c.name: [] for c in controllers}
    for slot, finished in enumerate(done):
        assert finished is not None
        out[controllers[owner[slot]].name].append(finished)
    return out


def _tail_value(controller: Controller, final_state: np.ndarray) -> float:
    """Q(s_T, μ(s_T)) for a learned controller; NaN for one without a critic."""
    if not isinstance(controller, ActorController):
        return float("nan")
    value = controller.bootstrap_value(final_state[None])
    return float(value[0]) if value is not None else float("nan")


class ControllerResult(BaseModel):
    controller: str
    scenarios: dict[str, Any]
    episodes: list[EpisodeMetrics]
    mixed_segments: list[dict[str, Any]] | None = None


def evaluate(config: EvalConfig) -> dict[str, Any]:
    """Run the evaluation, write traces, ``metrics.json`` and the report; return metrics."""
    policy, config = policy_and_env(config)
    scenarios = resolve_scenarios(config)
    controllers = [policy]
    if config.compare:
        controllers.append(load_controller(config.compare, config.env))
    names = [c.name for c in controllers]
    if len(set(names)) != len(names):
        raise EvalError(f"two controllers named {names[0]!r}: compare different kinds")
    out = config.out
    (out / "traces").mkdir(parents=True, exist_ok=True)
    frames_dir = out / "frames"
    frames_dir.mkdir(exist_ok=True)
    traces: dict[str, list[EpisodeTrace]] = {n: [] for n in names}
    frame_scenario = next(
        (s.name for s in scenarios if s.name == FRAME_SCENARIO), scenarios[0].name
    )
    for index, scenario in enumerate(scenarios):
        log.info("evaluating %s on %s (%d episodes)", names, scenario.name, scenario.episodes)
        frames = frames_dir if config.frames and scenario.name == frame_scenario else None
        got = run_scenario(config.sims, scenario, index * 1000, controllers, config.seed, frames)
        for name, episode_traces in got.items():
            for e, trace in enumerate(episode_traces):
                trace.save(out / "traces" / f"{name}_{scenario.name.replace(':', '_')}_{e}.npz")
            traces[name] += episode_traces
    metrics = summarise(config, traces)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    from trainer_client.report import write_report

    train_run = config.train_run
    metrics["report"] = str(write_report(out, metrics, traces, train_run))
    return metrics


def summarise(config: EvalConfig, traces: dict[str, list[EpisodeTrace]]) -> dict[str, Any]:
    result: dict[str, Any] = {
        "config": config.model_dump(mode="json", exclude={"env"}),
        "controllers": {},
    }
    for name, episode_traces in traces.items():
        episodes = [episode_metrics(t, config.gamma) for t in episode_traces]
        by_scenario: dict[str, list[EpisodeMetrics]] = {}
        for e in episodes:
            by_scenario.setdefault(e.scenario, []).append(e)
        entry = ControllerResult(
            controller=name,
            scenarios={s: scenario_metrics(es).model_dump() for s, es in by_scenario.items()},
            episodes=episodes,
        )
        mixed = [t for t in episode_traces if t.scenario == "mixed"]
        if mixed:
            entry.mixed_segments = [m.model_dump() for m in mixed_segments(mixed[0])]
        result["controllers"][name] = entry.model_dump()
    return result
