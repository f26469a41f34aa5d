"""Faults the trainer tests do not already cover: a restarted sim, a killed write, a full disk.

Already covered elsewhere (docs/hardening.md's faults table points there): a sim server
killed for good mid-training (``test_trainer.py::test_training_survives_a_sim_server_dying``),
killed and back for a vector env (``..._moves_envs_off_a_dead_server_and_back``), the
trainer killed and resumed (``..._killed_training_resumes_to_the_planned_step_count``),
the detector down and back (``test_detector_mode.py::test_outage_is_a_503_...``).

Here: the only sim server killed and restarted on its port mid-training (the trainer
waits for it, re-creates its envs and loses no transition); the checkpoint writer
SIGKILLed in the middle of its write, many times; and a full disk, two ways, each
honest about what it is: ``/dev/full`` (the kernel's own ENOSPC on every write) under
``save_atomic``, and ``RLIMIT_FSIZE`` on a real ``chaser train`` process (the kernel
refuses writes past the limit with EFBIG, as a full disk refuses them with ENOSPC).
"""

from __future__ import annotations

import json
import os
import random
import resource
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from training_helpers import tiny_train_config

from trainer_client import checkpoint
from trainer_client.checkpoint import CheckpointError, save_atomic
from trainer_client.local_server import LocalSimServer
from trainer_client.training import CHECKPOINT_NAME, Trainer, run


def test_training_waits_for_its_only_sim_to_restart_and_loses_nothing(tmp_path: Path) -> None:
    sim = LocalSimServer(log_path=tmp_path / "first.log")
    url = sim.start()
    trainer = Trainer(tiny_train_config(tmp_path / "run", [url], steps=300, seed=5))
    reborn = LocalSimServer(port=sim.port, log_path=tmp_path / "reborn.log")
    seen: dict[str, Any] = {}
    original_learn = trainer._learn

    def restart_later() -> None:
        time.sleep(1.0)  # the trainer finds nothing listening, then waits and probes
        reborn.start()

    def learn_and_kill(count: int) -> list[dict[str, float]]:
        if trainer.steps >= 120 and "states" not in seen:
            seen["steps"] = len(trainer.buffer)
            seen["states"] = trainer.buffer.state_dict()["states"].copy()
            sim.kill()
            seen["thread"] = threading.Thread(target=restart_later, daemon=True)
            seen["thread"].start()
        return original_learn(count)

    trainer._learn = learn_and_kill  # type: ignore[method-assign]
    try:
        summary = trainer.train()
    finally:
        sim.stop()
        if "thread" in seen:
            seen["thread"].join(timeout=60)
        reborn.stop()
    assert "states" in seen, "the sim was never killed"
    assert summary["steps"] == 300
    assert len(trainer.buffer) == 300  # every transition before, during and after is there
    saved = trainer.buffer.state_dict()["states"]
    assert np.array_equal(saved[: seen["steps"]], seen["states"])  # and unchanged
    kinds = [json.loads(line)["kind"] for line in (tmp_path / "run" / "events.jsonl").open()]
    assert "server_down" in kinds and "server_up" in kinds, kinds


WRITER = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import numpy as np
    from trainer_client.checkpoint import save_atomic
    path = Path(sys.argv[1])
    for version in range(1, 1000):
        # ~24 MB: each write takes long enough to be caught in the middle of.
        save_atomic({"version": version, "data": np.full((3_000_000,), version)}, path)
        print(version, flush=True)
    """
)


def test_a_checkpoint_write_killed_midway_leaves_the_previous_one_whole(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.pt"
    rng = random.Random(11)
    kills_mid_write = 0
    for _ in range(3):
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None
            first = proc.stdout.readline()  # one whole checkpoint is on disk
            assert first.strip(), "the writer died before its first checkpoint"
            deadline = time.monotonic() + 20
            time.sleep(rng.uniform(0.0, 0.3))
            while time.monotonic() < deadline and not list(tmp_path.glob(".checkpoint.pt.tmp-*")):
                time.sleep(0.001)
            mid_write = bool(list(tmp_path.glob(".checkpoint.pt.tmp-*")))
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.kill()
            proc.wait(timeout=10)
        kills_mid_write += mid_write
        saved = torch.load(path, weights_only=False)  # never torn
        assert saved["version"] >= 1
        assert (saved["data"] == saved["version"]).all()
        for tmp in tmp_path.glob(".checkpoint.pt.tmp-*"):
            tmp.unlink()  # a killed writer's leftover; never read (the next save replaces it)
    assert kills_mid_write >= 2, "the writer was hardly ever caught mid-write"


def test_a_full_disk_under_save_atomic_is_a_clear_error_and_keeps_the_old_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``/dev/full``: every write fails with the kernel's ENOSPC, as on a full disk."""
    path = tmp_path / "checkpoint.pt"
    save_atomic({"version": 1}, path)
    before = path.read_bytes()
    real_open = open

    def full_disk_open(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if ".tmp-" in str(file) and "w" in mode:
            return real_open("/dev/full", mode, *args, **kwargs)
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr(checkpoint, "open", full_disk_open, raising=False)
    with pytest.raises(CheckpointError, match="No space left on device") as refused:
        save_atomic({"version": 2, "data": np.zeros(100_000)}, path)
    assert str(path) in str(refused.value)
    assert path.read_bytes() == before
    assert torch.load(path, weights_only=False) == {"version": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def _limit_file_size(limit: int) -> None:
    """In the child: writes past ``limit`` bytes fail with EFBIG (instead of SIGXFSZ)."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


class Stopped(Exception):
    """Ends a run right after its first checkpoint, as a killed trainer would."""


def test_a_full_disk_stops_chaser_train_clearly_and_resume_carries_on(tmp_path: Path) -> None:
    with LocalSimServer(log_path=tmp_path / "sim.log") as url:
        out = tmp_path / "run"
        config = tiny_train_config(out, [url], 300, seed=5)
        trainer = Trainer(config)
        first_save = trainer.save

        def save_then_stop() -> None:
            first_save()
            raise Stopped

        trainer.save = save_then_stop  # type: ignore[method-assign]
        with pytest.raises(Stopped):
            trainer.train()
        ckpt = out / CHECKPOINT_NAME
        old = ckpt.read_bytes()
        assert torch.load(ckpt, weights_only=False)["steps"] == 100
        # The next checkpoint (200 transitions) is larger than this one (100): it
        # cannot be written, while the run's logs (a few kB) still can.
        limit = len(old) + 4096
        config_file = tmp_path / "run.json"
        config_file.write_text(config.model_dump_json())
        resume = [sys.executable, "-m", "chaser", "train", "--config", str(config_file)]
        resume += ["--sim", url, "--no-progress", "--resume"]
        full = subprocess.run(
            resume,
            capture_output=True,
            text=True,
            timeout=180,
            check=False,
            preexec_fn=lambda: _limit_file_size(limit),
        )
        assert full.returncode == 1, full.stdout[-1000:] + full.stderr[-2000:]
        message = full.stderr.strip().splitlines()[-1]
        assert message.startswith("chaser train: could not write checkpoint"), message
        assert str(ckpt) in message and "File too large" in message, message
        assert "--resume" in message
        assert ckpt.read_bytes() == old  # the old checkpoint, byte for byte
        assert not list(out.glob(".*.tmp-*")), "a temp file was left behind"

        summary = run(config, resume=True)  # space again: the run carries on from step 100
        assert summary["steps"] == 300
        assert torch.load(ckpt, weights_only=False)["steps"] == 300
