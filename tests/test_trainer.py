"""The trainer side: the remote env and vector env against real sim servers on loopback,
DDPG on a task small enough to learn in seconds, exact checkpoints, a killed and
resumed training process, and a sim server that dies in the middle of training.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from training_helpers import tiny_train_config

from shared_schemas.config import EnvConfig
from trainer_client.ddpg import DDPG, DDPGConfig
from trainer_client.local_server import LocalSimServer, free_port
from trainer_client.noise import OUNoise
from trainer_client.policy import load_policy
from trainer_client.remote_env import RemoteChaseEnv
from trainer_client.replay import ReplayBuffer
from trainer_client.ship import ship
from trainer_client.sim_client import RetryPolicy, SimClient, SimUnavailable
from trainer_client.training import CHECKPOINT_NAME, Trainer
from trainer_client.vector_env import AllSimsUnavailable, RemoteVectorEnv

FAST_RETRY = RetryPolicy(attempts=2, backoff_s=0.05, max_backoff_s=0.1)
# An episode that does not end by itself during a test.
LONG = EnvConfig(scenario="straight", lost_limit=100_000)


@pytest.fixture(scope="module")
def servers() -> Iterator[list[str]]:
    with LocalSimServer() as a, LocalSimServer() as b:
        yield [a, b]


# ---- remote env and vector env -------------------------------------------------------


def test_remote_env_passes_gymnasium_check(servers: list[str]) -> None:
    env = RemoteChaseEnv(servers[0], EnvConfig(scenario="zigzag"))
    try:
        check_env(env, skip_render_check=True)
        state, info = env.reset(seed=5)
        assert state.shape == (5, 8)
        assert env.observation_space.contains(state)
        _, reward, _, _, info = env.step(np.array([0.3, 0.0, 0.0, 0.0], dtype=np.float32))
        terms = info["reward_terms"]
        expected = 0.4 * terms["track"] + 0.4 * terms["align"] + 0.2 * terms["penalty"]
        assert float(reward) == pytest.approx(expected)
    finally:
        env.close()


def test_vector_env_spreads_envs_and_steps_all_servers(servers: list[str]) -> None:
    vec = RemoteVectorEnv(servers, 4, LONG, seed=1)
    try:
        assert [s.server for s in vec.slots] == [0, 1, 0, 1]
        states, _ = vec.reset()
        assert states.shape == (4, 5, 8)
        for _ in range(3):
            states, rewards, _, _, infos = vec.step(np.zeros((4, 4)))
        assert rewards.shape == (4,) and np.isfinite(rewards).all()
        assert not infos["lost"].any()
        assert [r.info.step for r in vec.results if r is not None] == [3, 3, 3, 3]
    finally:
        vec.close()


def test_vector_env_autoreset_keeps_final_state(servers: list[str]) -> None:
    vec = RemoteVectorEnv(servers[:1], 2, EnvConfig(scenario="straight", max_steps=3), seed=2)
    try:
        vec.reset()
        for _ in range(2):
            vec.step(np.zeros((2, 4)))
        states, _, term, trunc, infos = vec.step(np.zeros((2, 4)))
        assert trunc.all() and not term.any()
        assert infos["_final_obs"].all()
        # The returned state starts the next episode; the final one is the episode's last.
        assert not np.array_equal(states, infos["final_obs"])
        assert [s.episodes for s in vec.slots] == [2, 2]
    finally:
        vec.close()


def test_vector_env_without_autoreset_plays_one_episode_per_slot(servers: list[str]) -> None:
    config = EnvConfig(scenario="straight", max_steps=4)
    vec = RemoteVectorEnv(servers, 2, config, seed=2, autoreset=False, lanes=[0, 0])
    try:
        vec.reset()
        steps = 0
        while vec.active.any() and steps < 10:
            vec.step(np.zeros((2, 4)))
            steps += 1
        assert steps == 4
        assert not vec.active.any()
        # The same lane gives the same episode on both servers.
        a, b = vec.results
        assert a is not None and b is not None
        assert a.info.intruder.position == b.info.intruder.position
    finally:
        vec.close()


def test_vector_env_moves_envs_off_a_dead_server_and_back(tmp_path: Path) -> None:
    with LocalSimServer() as survivor:
        doomed = LocalSimServer(log_path=tmp_path / "doomed.log")
        url = doomed.start()
        config = EnvConfig(scenario="straight", max_steps=6, lost_limit=100_000)
        vec = RemoteVectorEnv(
            [survivor, url], 2, config, seed=4, retry=FAST_RETRY, probe_interval_s=0.1
        )
        try:
            vec.reset()
            vec.step(np.zeros((2, 4)))
            doomed.kill()
            _, _, _, _, infos = vec.step(np.zeros((2, 4)))
            assert infos["lost"].tolist() == [False, True]
            assert [s.server for s in vec.slots] == [0, 0]
            assert [e.kind for e in vec.events] == ["server_down", "env_moved"]
            for _ in range(3):  # both keep stepping on the survivor
                _, _, _, _, infos = vec.step(np.zeros((2, 4)))
                assert not infos["lost"].any()

            reborn = LocalSimServer(port=doomed.port, log_path=tmp_path / "reborn.log")
            reborn.start()
            try:
                deadline = time.monotonic() + 20
                while vec.slots[1].server != 1 and time.monotonic() < deadline:
                    vec.step(np.zeros((2, 4)))
                    time.sleep(0.05)
                kinds = [e.kind for e in vec.events]
                assert "server_up" in kinds
                assert vec.slots[1].server == 1, kinds  # home again after an episode end
            finally:
                reborn.stop()
        finally:
            vec.close()


# ---- DDPG -----------------------------------------------------------------------------


def _servo_return(agent: DDPG, rng: np.random.Generator, episodes: int = 20) -> float:
    """A 1-D servo in the state layout: drive the box centre offset to zero with a[3]."""
    total = 0.0
    for _ in range(episodes):
        x = rng.uniform(-0.4, 0.4)
        for _ in range(20):
            state = _servo_state(x)
            a = agent.act(state[None])[0]
            x = float(np.clip(x - 0.1 * a[3], -0.5, 0.5))
            total += -abs(x)
    return total / episodes


def _servo_state(x: float) -> np.ndarray:
    state = np.zeros((5, 8), dtype=np.float32)
    state[:, 0], state[:, 2] = 0.5 + x - 0.02, 0.5 + x + 0.02
    state[:, 1], state[:, 3] = 0.48, 0.52
    return state


def test_ddpg_learns_a_small_servo_task() -> None:
    torch.set_num_threads(1)  # tiny nets: threads only add overhead (and contend with CI)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = DDPGConfig(
        hidden=[64, 64],
        batch_size=64,
        gamma=0.9,
        tau=0.01,
        reward_scale=1.0,
        reward_offset=0.0,
        base_controller="none",
    )
    agent = DDPG(cfg, history=5)
    before = _servo_return(agent, np.random.default_rng(1))
    buffer = ReplayBuffer(20_000, (5, 8), 4)
    noise = OUNoise(1, 4, rng, sigma=0.5)
    x = rng.uniform(-0.4, 0.4)
    for t in range(2000):
        if t % 20 == 0:
            x, _ = rng.uniform(-0.4, 0.4), noise.reset(0)
        s = _servo_state(x)
        a = np.clip(agent.act(s[None])[0] + noise.sample()[0], -1, 1)
        x = float(np.clip(x - 0.1 * a[3], -0.5, 0.5))
        buffer.add(s[None], a[None], np.array([-abs(x)]), _servo_state(x)[None], np.zeros(1))
        if len(buffer) >= 256:
            agent.update(buffer.sample(64, rng))
    after = _servo_return(agent, np.random.default_rng(1))
    # Doing nothing scores about -4 an episode, the best policy about -0.7.
    assert after > before + 1.5, (before, after)
    assert after > -1.5, after


def test_ddpg_bootstraps_on_truncation_not_on_termination() -> None:
    config = DDPGConfig(hidden=[8], reward_scale=1.0, reward_offset=2.0, gamma=0.5)
    agent = DDPG(config, history=5)
    with torch.no_grad():
        for p in agent.critic_target.parameters():
            p.zero_()
        agent.critic_target.head.bias.fill_(10.0)  # Q'(s', ·) = 10 everywhere
    s = np.zeros((2, 5, 8), dtype=np.float32)
    a = np.zeros((2, 4), dtype=np.float32)
    r = np.array([1.0, 1.0], dtype=np.float32)
    terminated = np.array([0.0, 1.0], dtype=np.float32)  # a truncation, then a termination
    q = agent.value(s, a)
    loss = agent.update((s, a, r, s, terminated))["critic_loss"]
    # Targets: (1 + 2) + 0.5·10 where the episode was cut, 1 + 2 where it ended.
    assert loss == pytest.approx(np.mean((q - np.array([8.0, 3.0])) ** 2), rel=1e-5)


def _textbook_update(agent: DDPG, batch: tuple[np.ndarray, ...]) -> None:
    """DDPG's update written plainly (Lillicrap et al. 2016, with this project's loss
    scaling): the actor's loss backpropagated through a critic that keeps its grads, and
    the targets moved one tensor at a time."""
    cfg = agent.config
    s, a, r, s2, terminated = (torch.as_tensor(x, dtype=torch.float32) for x in batch)
    with torch.no_grad():
        y = cfg.reward_scale * (r + cfg.reward_offset) + cfg.gamma * (
            1.0 - terminated
        ) * agent.critic_target(s2, agent.actor_target(s2))
    critic_loss = torch.nn.functional.mse_loss(agent.critic(s, a), y)
    agent.critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward()
    torch.nn.utils.clip_grad_norm_(agent.critic.parameters(), cfg.grad_clip)
    agent.critic_opt.step()
    mu = agent.actor(s)
    q = agent.critic(s, mu)
    actor_loss = -q.mean() / q.abs().mean().detach().clamp_min(1e-6)
    actor_loss = actor_loss + cfg.residual_penalty * mu.pow(2).sum(dim=1).mean()
    agent.actor_opt.zero_grad(set_to_none=True)
    actor_loss.backward()
    torch.nn.utils.clip_grad_norm_(agent.actor.parameters(), cfg.grad_clip)
    agent.actor_opt.step()
    with torch.no_grad():
        for target, source in (
            (agent.actor_target, agent.actor),
            (agent.critic_target, agent.critic),
        ):
            for t, p in zip(target.parameters(), source.parameters(), strict=True):
                t.lerp_(p, cfg.tau)


def test_ddpg_update_is_the_textbook_update_bit_for_bit() -> None:
    """``DDPG.update`` skips the critic's weight gradients in the actor's backward pass
    and moves each target network in one call; after 20 updates every tensor of both
    networks, their targets and the optimisers' moments equals the plain update's."""
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(1_000, (5, 8), 4)
    n = 1_000
    buffer.add(
        rng.random((n, 5, 8)),
        rng.uniform(-1, 1, (n, 4)),
        rng.random(n),
        rng.random((n, 5, 8)),
        (rng.random(n) < 0.1).astype(np.float32),
    )
    torch.manual_seed(0)
    fast = DDPG(DDPGConfig(hidden=[32, 32]), history=5)
    torch.manual_seed(0)
    plain = DDPG(DDPGConfig(hidden=[32, 32]), history=5)
    for _ in range(20):
        batch = buffer.sample(32, rng)
        fast.update(batch)
        _textbook_update(plain, batch)
    assert all(p.requires_grad for p in fast.critic.parameters())  # given back
    assert _flat(fast.state_dict() | {"updates": 0}) == _flat(plain.state_dict() | {"updates": 0})
    assert fast.updates == 20


def _spread_of_actions(term: str, weight: float) -> float:
    """An actor trained where the best a[0] follows the state's first number; the mean
    distance of its actions between the pairs its smoothness term looks at."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n = 2_000
    s = rng.random((n, 5, 8)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    r = -((a[:, 0] - (2 * s[:, -1, 0] - 1)) ** 2)
    s2 = rng.random((n, 5, 8)).astype(np.float32)  # each step's next state far away
    buffer = ReplayBuffer(n, (5, 8), 4)
    buffer.add(s, a, r, s2, np.zeros(n, dtype=np.float32))
    sigma = 0.3
    fields = {"temporal": "temporal_smoothness", "spatial": "spatial_smoothness"}
    cfg = DDPGConfig(
        hidden=[32, 32],
        actor_lr=1e-3,
        reward_scale=1.0,
        reward_offset=0.0,
        critic_warmup_updates=100,
        residual_penalty=0.0,
        smoothness_sigma=sigma,
        **{fields[term]: weight},
    )
    agent = DDPG(cfg, history=5)
    for _ in range(400):
        agent.update(buffer.sample(64, rng))
    if term == "temporal":
        other = s2
    else:
        scale = agent.actor.scaler.scale.reshape(5, 8).numpy()
        other = s + sigma * scale * rng.standard_normal(s.shape).astype(np.float32)
    return float(np.linalg.norm(agent.act(s) - agent.act(other), axis=1).mean())


@pytest.mark.parametrize("term", ["temporal", "spatial"])
def test_each_smoothness_term_draws_the_actions_it_compares_together(term: str) -> None:
    """CAPS's terms: without them the actor's a[0] follows the state across the
    compared pairs; with them its actions there come closer by more than half."""
    torch.set_num_threads(1)
    free = _spread_of_actions(term, 0.0)
    smoothed = _spread_of_actions(term, 3.0)
    assert free > 0.2, free  # the task does make the actions differ
    assert smoothed < 0.5 * free, (free, smoothed)


# ---- checkpoints and resume -----------------------------------------------------------


def _flat(state: object) -> list[object]:
    """Every leaf of a nested checkpoint, in order, for exact comparison."""
    if isinstance(state, dict):
        return [x for k in sorted(state, key=str) for x in [k, *_flat(state[k])]]
    if isinstance(state, list | tuple):
        return [x for v in state for x in _flat(v)]
    if isinstance(state, torch.Tensor):
        return [state.detach().cpu().numpy().tobytes()]
    if isinstance(state, np.ndarray):
        return [state.tobytes()]
    return [state]


def test_checkpoint_restores_the_whole_trainer_exactly(servers: list[str], tmp_path: Path) -> None:
    config = tiny_train_config(tmp_path / "run", servers, steps=120)
    trainer = Trainer(config)
    trainer.train()
    saved = torch.load(tmp_path / "run" / CHECKPOINT_NAME, weights_only=False)
    assert saved["steps"] == 120 and saved["agent"]["updates"] > 0
    assert saved["buffer"]["size"] == 120

    restored = Trainer(config)
    restored.load_state_dict(saved)
    again = restored.state_dict()
    again["vec"] = saved["vec"]  # the vector env is rebuilt on train(); its state is loaded then
    assert _flat(again) == _flat(saved)
    # The restored generators continue the same streams.
    assert restored.rng.random() == trainer.rng.random()


def _train_cmd(out: Path, sims: list[str], steps: int, resume: bool = False) -> list[str]:
    config = out.parent / f"{out.name}.json"
    tiny = tiny_train_config(out, sims, steps).model_dump(mode="json")
    config.write_text(json.dumps(tiny))
    cmd = [sys.executable, "-m", "chaser", "train", "--config", str(config)]
    cmd += ["--sim", ",".join(sims), "--no-progress"]
    return [*cmd, "--resume"] if resume else cmd


def test_killed_training_resumes_to_the_planned_step_count(
    servers: list[str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    planned = 600
    proc = subprocess.Popen(
        _train_cmd(out, servers, planned), stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    ckpt = out / CHECKPOINT_NAME
    deadline = time.monotonic() + 120
    while not ckpt.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert ckpt.exists(), proc.communicate()[0].decode()[-2000:]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    at_kill = torch.load(ckpt, weights_only=False)
    assert 0 < at_kill["steps"] < planned

    done = subprocess.run(
        _train_cmd(out, servers, planned, resume=True),
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    final = torch.load(ckpt, weights_only=False)
    assert final["steps"] == planned
    assert final["buffer"]["size"] == planned  # nothing saved before the kill was lost
    saved_part = at_kill["buffer"]["size"]
    assert np.array_equal(final["buffer"]["states"][:saved_part], at_kill["buffer"]["states"])
    assert json.loads((out / "summary.json").read_text())["steps"] == planned
    # Rows the killed run wrote after its checkpoint were dropped: no episode twice.
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    episodes = [int(r["episode"]) for r in rows]
    assert len(episodes) == len(set(episodes))
    steps = [int(r["step"]) for r in rows]
    assert steps == sorted(steps)
    # A fresh run into the same directory is refused instead of mixing two runs.
    again = subprocess.run(
        _train_cmd(out, servers, planned), capture_output=True, text=True, timeout=120, check=False
    )
    assert again.returncode == 2 and "--resume" in again.stderr


def test_training_survives_a_sim_server_dying_and_takes_it_back(
    servers: list[str], tmp_path: Path
) -> None:
    doomed = LocalSimServer(log_path=tmp_path / "doomed.log")
    url = doomed.start()
    reborn = LocalSimServer(port=doomed.port, log_path=tmp_path / "reborn.log")
    env = EnvConfig(scenario="straight", max_steps=20, lost_limit=100_000)
    config = tiny_train_config(
        tmp_path / "run", [servers[0], url], steps=400, env=env, probe_interval_s=0.1
    )
    trainer = Trainer(config)
    original_learn = trainer._learn

    def learn_then_kill_then_restart(count: int) -> list[dict[str, float]]:
        # In the learner's thread: the run is held while the server starts again.
        if 150 <= trainer.steps < 200:
            doomed.kill()  # once: a dead server is left alone
        elif trainer.steps >= 200 and reborn.process is None:
            reborn.start()
        return original_learn(count)

    trainer._learn = learn_then_kill_then_restart  # type: ignore[method-assign]
    try:
        summary = trainer.train()
    finally:
        doomed.stop()
        reborn.stop()
    assert trainer.vec is not None and trainer.vec.probe_interval_s == 0.1
    assert summary["steps"] == 400
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").open()]
    kinds = [(e["kind"], e["url"]) for e in events]
    down, up = kinds.index(("server_down", url)), kinds.index(("server_up", url))
    assert ("env_moved", servers[0]) in kinds[down:up], "the dead server's env moved over"
    assert ("env_moved", url) in kinds[up:], "and went home once its server answered again"
    assert len(trainer.buffer) == 400


def test_training_gives_up_after_its_outage_timeout_and_keeps_a_checkpoint(
    tmp_path: Path,
) -> None:
    doomed = LocalSimServer(log_path=tmp_path / "doomed.log")
    url = doomed.start()
    config = tiny_train_config(
        tmp_path / "run", [url], steps=400, probe_interval_s=0.1, outage_timeout_s=1.5
    )
    trainer = Trainer(config)
    original_learn = trainer._learn

    def learn_then_kill(count: int) -> list[dict[str, float]]:
        if trainer.steps >= 60:
            doomed.kill()  # the only server: nothing is left to move to
        return original_learn(count)

    trainer._learn = learn_then_kill  # type: ignore[method-assign]
    started = time.monotonic()
    try:
        with pytest.raises(AllSimsUnavailable, match=r"no sim server answered for 1\.5 s"):
            trainer.train()
    finally:
        doomed.stop()
    assert time.monotonic() - started < 60, "the wait is the config's 1.5 s, not the 300 s default"
    saved = torch.load(tmp_path / "run" / CHECKPOINT_NAME, weights_only=False)
    assert 60 <= saved["steps"] < 400, "what was learned before the outage is kept"


def test_vector_env_starts_without_a_dead_server_and_refuses_when_none_answers(
    servers: list[str],
) -> None:
    dead = f"http://127.0.0.1:{free_port()}"
    vec = RemoteVectorEnv([dead, servers[0]], 2, LONG, retry=FAST_RETRY)
    try:
        assert [s.server for s in vec.slots] == [1, 1]
        assert vec.events[0].kind == "server_down" and vec.events[0].url == dead
    finally:
        vec.close()
    with pytest.raises(AllSimsUnavailable, match="start-up"):
        RemoteVectorEnv([dead], 1, LONG, retry=FAST_RETRY)


def test_client_reports_a_server_that_resets_connections_as_unavailable() -> None:
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    port = listener.getsockname()[1]
    stop = threading.Event()

    def accept_and_close() -> None:
        listener.settimeout(0.2)
        for _ in range(50):  # bounded: at most 50 connections or 10 s
            if stop.is_set():
                return
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            conn.close()

    thread = threading.Thread(target=accept_and_close, daemon=True)
    thread.start()
    try:
        client = SimClient(f"http://127.0.0.1:{port}", retry=RetryPolicy(attempts=1))
        with pytest.raises(SimUnavailable):
            client.health()
    finally:
        stop.set()
        thread.join(timeout=5)
        listener.close()


def test_vector_env_places_envs_elsewhere_when_a_server_is_full(servers: list[str]) -> None:
    with LocalSimServer(extra_args=["--max-envs", "1"]) as tight:
        vec = RemoteVectorEnv([tight, servers[0]], 3, LONG, retry=FAST_RETRY)
        try:
            assert [s.server for s in vec.slots] == [0, 1, 1]  # slot 2's home is at its cap
            vec.reset()
            _, _, _, _, infos = vec.step(np.zeros((3, 4)))
            assert not infos["lost"].any()
        finally:
            vec.close()


def test_ship_copies_a_run_and_records_how_it_was_made(servers: list[str], tmp_path: Path) -> None:
    run = tmp_path / "run"
    Trainer(tiny_train_config(run, servers[:1], steps=40)).train()
    record = json.loads(
        ship(run, "chaser train --steps 40", target=tmp_path / "shipped").read_text()
    )
    assert record["command"] == "chaser train --steps 40"
    assert record["trained"]["steps"] == 40 and record["size_bytes"] > 0
    assert (tmp_path / "shipped" / "shipped_run" / "episodes.csv").exists()
    controller = load_policy(str(tmp_path / "shipped" / "shipped.pt"))
    assert controller.name == "ddpg+pid"
    assert controller.act(np.zeros((1, 5, 8), dtype=np.float32)).shape == (1, 4)


def test_snapshot_choice_takes_every_nth_and_the_last(tmp_path: Path) -> None:
    from trainer_client.select import snapshots

    (tmp_path / "snapshots").mkdir()
    for steps in range(10_000, 110_000, 10_000):
        (tmp_path / "snapshots" / f"policy_{steps:07d}.pt").write_bytes(b"")
    chosen = [p.name for p in snapshots(tmp_path, 4)]
    assert chosen == ["policy_0040000.pt", "policy_0080000.pt", "policy_0100000.pt"]


class _TurnAway:
    """Turns a quarter turn at full yaw rate, then hovers: the intruder leaves the
    camera's side within a second and never comes back into it."""

    name = "turn-away"

    def __init__(self) -> None:
        self.steps = 0

    def reset(self, env: int) -> None:
        self.steps = 0

    def act(self, states: np.ndarray) -> np.ndarray:
        self.steps += 1
        yaw = 1.0 if self.steps <= 10 else 0.0  # 90 degrees a second, for 1 s
        return np.tile([0.0, 0.0, 0.0, yaw], (len(states), 1))

    def value(self, states: np.ndarray, actions: np.ndarray) -> None:
        del states, actions


def test_endurance_runs_tell_a_controller_that_loses_the_intruder(servers: list[str]) -> None:
    from trainer_client.pid import PIDConfig, PIDController
    from trainer_client.select import ENDURANCE_LOSS_LIMIT, VALIDATION_SEED, endurance_losses

    pid = PIDController(PIDConfig())
    kept = endurance_losses(servers, pid, runs=2, seed=VALIDATION_SEED, steps=300)
    lost = endurance_losses(servers, _TurnAway(), runs=2, seed=VALIDATION_SEED, steps=300)
    assert len(kept) == len(lost) == 2
    assert max(kept) < ENDURANCE_LOSS_LIMIT, kept
    assert min(lost) >= ENDURANCE_LOSS_LIMIT, lost


def test_selection_passes_over_a_snapshot_that_lost_an_endurance_run() -> None:
    from trainer_client.select import choose

    points = [
        {"steps": 40_000, "accuracy": 0.90, "endurance_longest_loss": 3},
        {"steps": 80_000, "accuracy": 0.93, "endurance_longest_loss": 19_722},
        {"steps": 120_000, "accuracy": 0.91, "endurance_longest_loss": 4},
    ]
    assert choose(points)["steps"] == 120_000
    all_lost = [dict(p, endurance_longest_loss=500) for p in points]
    assert choose(all_lost)["steps"] == 80_000  # none kept it: the most accurate
    unflown = [{k: v for k, v in p.items() if k != "endurance_longest_loss"} for p in points]
    assert choose(unflown)["steps"] == 80_000  # no endurance runs: accuracy alone


@pytest.mark.parametrize(
    ("option", "value"), [("--every", "0"), ("--episodes", "0"), ("--endurance", "-1")]
)
def test_selection_refuses_a_count_out_of_range(
    option: str,
    value: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from trainer_client.select import main

    monkeypatch.setattr("sys.argv", ["select", str(tmp_path), option, value])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    assert option in capsys.readouterr().err
