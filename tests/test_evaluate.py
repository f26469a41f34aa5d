"""``chaser eval`` end to end against a real sim server: the shipped policy and the PID
fly the same seeded episodes, metrics.json and the report are written, custom
trajectories load from JSON, and bad requests get clear errors.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from shared_schemas.config import EnvConfig, OracleNoise, TrackHysteresis
from sim_server.env import ChaseEnv
from trainer_client import checkpoint
from trainer_client.evaluate import (
    EVAL_SEED,
    EvalConfig,
    EvalError,
    policy_and_env,
    resolve_scenarios,
    run_scenario,
)
from trainer_client.local_server import LocalSimServer
from trainer_client.metrics import EpisodeTrace
from trainer_client.pid import PIDController
from trainer_client.policy import SHIPPED_POLICY, ActorController, PolicyError, load_policy

# The shipped policy must track at least this well where the PID does (short check;
# docs/results.md has the full evaluation).
SHIPPED_MIN_ACCURACY = 0.9
DRONE_DETECTION_FLOOR = 0.8
"""Of a 60-step PID chase in detector mode at 320x240, the frames where the shipped
detector's box matches the drone's own pixels: measured 100 % (against the hull box
67.8 %), 12 m behind, with the detector's track on (its default; their first stage
alone: 89.1 and 61.4 %, the weights before it 91.5 and 67.8 %); docs/results.md's
detector-mode table has 96.2-98.3 % on the six scenarios flown 9-10 m behind, with the
first stage alone."""


@pytest.fixture(scope="module")
def sim() -> Iterator[str]:
    with LocalSimServer() as url:
        yield url


def _eval(sim: str, out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "chaser", "eval", "--sim", sim, "--out", str(out), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)


def test_shipped_policy_and_pid_fly_the_same_episodes(sim: str, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    done = _eval(
        sim,
        out,
        "--policy",
        "shipped",
        "--compare",
        "pid",
        "--scenario",
        "straight,high_speed",
        "--episodes",
        "1",
        "--json",
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    printed = json.loads(done.stdout)
    assert set(printed) == {"ddpg+pid", "pid"}
    for scenario in ("straight", "high_speed"):
        assert printed["ddpg+pid"][scenario]["tracking_accuracy"] >= SHIPPED_MIN_ACCURACY
    metrics = json.loads((out / "metrics.json").read_text())
    controllers = metrics["controllers"]
    ddpg, pid = controllers["ddpg+pid"]["episodes"], controllers["pid"]["episodes"]
    assert [e["seed"] for e in ddpg] == [e["seed"] for e in pid]  # the same intruders
    assert ddpg[0]["value_error"] is not None and pid[0]["value_error"] is None
    report = (out / "report.md").read_text()
    assert "straight" in report and (out / "report.html").exists()
    assert (out / "plots" / "fig9_scenario_reward.png").stat().st_size > 1000
    assert len(list((out / "traces").glob("*.npz"))) == 4


def test_json_output_is_json_alone_when_eval_starts_its_own_sim(tmp_path: Path) -> None:
    """Without ``--sim`` the command starts a sim server on loopback and says so, on
    stderr: with ``--json`` its stdout is the JSON and nothing else, for a pipe."""
    path = tmp_path / "line.json"
    waypoints = [{"t": 0, "x": 30, "y": 0, "z": 10}, {"t": 3, "x": 45, "y": 0, "z": 10}]
    path.write_text(json.dumps({"waypoints": waypoints}))
    cmd = [sys.executable, "-m", "chaser", "eval", "--policy", "pid", "--json", "--no-frames"]
    cmd += ["--scenario", f"custom:{path}", "--out", str(tmp_path / "eval")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert set(json.loads(done.stdout)) == {"pid"}
    assert "no --sim given: starting a sim server on loopback" in done.stderr


def test_custom_trajectory_from_json(sim: str, tmp_path: Path) -> None:
    path = tmp_path / "square.json"
    waypoints = [
        {"t": 0, "x": 30, "y": 0, "z": 10},
        {"t": 10, "x": 80, "y": 0, "z": 10},
        {"t": 20, "x": 80, "y": 50, "z": 12},
    ]
    path.write_text(json.dumps({"waypoints": waypoints}))
    out = tmp_path / "eval"
    done = _eval(sim, out, "--policy", "pid", "--scenario", f"custom:{path}", "--episodes", "1")
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    episode = metrics["controllers"]["pid"]["episodes"][0]
    assert episode["scenario"] == "custom:square"
    assert episode["planned_steps"] == 200  # 20 s of waypoints at dt = 0.1 s
    assert episode["steps"] <= 200


def test_bad_scenario_and_missing_detector_are_clear_errors(sim: str, tmp_path: Path) -> None:
    done = _eval(sim, tmp_path / "a", "--policy", "pid", "--scenario", "loop_the_loop")
    assert done.returncode == 2 and "loop_the_loop" in done.stderr
    with pytest.raises(EvalError, match="detector"):
        resolve_scenarios(EvalConfig(sims=[sim], obs="detector", scenarios=["straight"]))
    bad = tmp_path / "bad.json"
    bad.write_text('{"waypoints": [{"t": 0, "x": 0}]}')
    with pytest.raises(EvalError, match="custom trajectory"):
        resolve_scenarios(EvalConfig(sims=[sim], scenarios=[f"custom:{bad}"]))


def test_scenario_specs_expand_to_the_paper_evaluation(sim: str) -> None:
    scenarios = resolve_scenarios(EvalConfig(sims=[sim], scenarios=["all"], episodes=2))
    names = [s.name for s in scenarios]
    assert names[-2:] == ["mixed", "endurance"] and len(names) == 10
    mixed, endurance = scenarios[-2], scenarios[-1]
    assert (mixed.env.max_steps, mixed.episodes) == (17_500, 1)
    assert (endurance.env.max_steps, endurance.env.scenario.value) == (30_000, "varying_speed")
    assert all(s.episodes == 2 and s.env.max_steps == 1500 for s in scenarios[:-2])
    assert all(s.env.scenery == "plain" for s in scenarios)
    textured = resolve_scenarios(EvalConfig(sims=[sim], scenarios=["mixed"], scenery="textured"))
    assert textured[0].env.scenery == "textured"


def test_the_track_reaches_the_envs_detector_link(sim: str, tmp_path: Path) -> None:
    url = "http://127.0.0.1:8200"
    config = EvalConfig(sims=[sim], obs="detector", detector=url, scenarios=["straight"])
    assert resolve_scenarios(config)[0].env.detector.track == TrackHysteresis()
    off = config.model_copy(update={"track": TrackHysteresis(enabled=False)})
    link = resolve_scenarios(off)[0].env.detector
    assert (link.url, link.track.enabled) == (url, False)
    done = _eval(sim, tmp_path / "a", "--policy", "pid", "--track-fraction", "1.5")
    assert done.returncode == 2 and "threshold_fraction" in done.stderr


def _forward_steps(policy: ActorController, steps: int = 1_500) -> tuple[float, float]:
    """Mean change a step of the forward command's two shares, the PID's and the
    residual's, in m/s, over a seeded varying-speed chase flown in process."""
    env_config = EnvConfig.model_validate(policy.meta["env"])
    env = ChaseEnv(env_config.model_copy(update={"scenario": "varying_speed", "max_steps": steps}))
    try:
        state, _ = env.reset(seed=EVAL_SEED)
        policy.reset(0)
        base, flown = [], []
        for _ in range(steps):
            action = policy.act(state[None])[0]
            assert policy.last_base is not None
            base.append(policy.last_base[0, 0])
            flown.append(action[0])
            state, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    finally:
        env.close()
    residual = np.asarray(flown) - np.asarray(base)
    scale = env_config.action.max_forward_mps
    pid_share = scale * float(np.abs(np.diff(base)).mean())
    return pid_share, scale * float(np.abs(np.diff(residual)).mean())


def test_the_shipped_residual_moves_the_forward_command_less_than_the_pid() -> None:
    """A residual whose forward share jumps from step to step makes the velocity loop
    pitch the chaser, and its camera, back and forth; the PID's climb loop then
    chatters on the jumping box. The policy shipped before this check (2026-12-13)
    moved its share 0.39 m/s a step against the PID's 0.15 here and lost the intruder in 5
    of 10 endurance runs (docs/results.md); the shipped one is trained smooth (CAPS)."""
    pid_share, residual_share = _forward_steps(load_policy("shipped"))
    assert pid_share > 0.0
    assert residual_share < pid_share, (pid_share, residual_share)


def test_policy_files_are_checked(tmp_path: Path) -> None:
    assert SHIPPED_POLICY.exists(), "the shipped policy is committed with the code"
    assert load_policy("shipped").base is not None  # a residual on the PID
    with pytest.raises(PolicyError, match="no policy file"):
        load_policy(str(tmp_path / "missing.pt"))
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(PolicyError):
        load_policy(str(junk))


def test_evaluation_observes_without_the_training_noise(tmp_path: Path) -> None:
    data = checkpoint.load(SHIPPED_POLICY, weights_only=True)
    noise = OracleNoise(edge_jitter=0.1, miss_rate=[(5.0, 0.2), (25.0, 0.3)])
    data["env"] = {**data["env"], "oracle_noise": noise.model_dump(mode="json")}
    noisy = tmp_path / "noisy.pt"
    checkpoint.save_atomic(data, noisy)
    _, config = policy_and_env(EvalConfig(sims=["http://127.0.0.1:9"], policy=str(noisy)))
    assert config.env.oracle_noise == OracleNoise()  # the evaluation's: the exact oracle
    assert config.env.camera == EnvConfig.model_validate(data["env"]).camera  # the policy's
    asked = EvalConfig(
        sims=["http://127.0.0.1:9"], policy=str(noisy), env=EnvConfig(oracle_noise=noise)
    )
    assert policy_and_env(asked)[1].env.oracle_noise == noise  # asked for, it is kept


def test_evaluation_fails_loudly_when_a_sim_server_dies(sim: str) -> None:
    doomed = LocalSimServer()
    url = doomed.start()

    class KillsItsServer(PIDController):
        """The PID, except that on its 5th step the first sim server dies."""

        calls = 0

        def act(self, states: np.ndarray) -> np.ndarray:
            self.calls += 1
            if self.calls == 5:
                doomed.kill()
            return super().act(states)

    try:
        config = EvalConfig(sims=[url, sim], scenarios=["straight"], episodes=2)
        scenario = resolve_scenarios(config)[0]
        with pytest.raises(EvalError, match="sim server failed during straight"):
            run_scenario([url, sim], scenario, 0, [KillsItsServer()], EVAL_SEED)
    finally:
        doomed.stop()


def test_detector_mode_scores_the_detector_against_both_boxes(sim: str, tmp_path: Path) -> None:
    """A real detector service (the shipped weights) and rendered frames: the trace keeps
    the drone's own box beside the hull's, and the metrics score the detector on both."""
    path = tmp_path / "line.json"
    waypoints = [{"t": 0, "x": 30, "y": 0, "z": 10}, {"t": 6, "x": 60, "y": 0, "z": 10}]
    path.write_text(json.dumps({"waypoints": waypoints}))
    out = tmp_path / "eval"
    done = _eval(
        sim, out, "--policy", "pid", "--obs", "detector", "--scenario", f"custom:{path}",
        "--episodes", "1",
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    episode = json.loads((out / "metrics.json").read_text())["controllers"]["pid"]["episodes"][0]
    assert episode["steps"] == 60
    assert episode["drone_detection_rate"] >= DRONE_DETECTION_FLOOR
    assert episode["detection_rate"] is not None
    trace = EpisodeTrace.load(next((out / "traces").glob("*.npz")))
    in_view = trace.visible & np.isfinite(trace.true_box).all(axis=1)
    found = np.isfinite(trace.drone_box).all(axis=1)
    assert found[in_view].mean() >= 0.9  # the drone's pixels are there wherever its hull is
    assert not found[~in_view].any()
    assert "drone's pixels" in (out / "report.md").read_text()
