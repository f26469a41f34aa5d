"""Where a training run writes what it measures: a CSV per kind of row and TensorBoard.

``episodes.csv`` has one row per finished episode, ``train.csv`` one row per log
interval; the same numbers go to TensorBoard under ``episode/…`` and ``train/…``.
On ``--resume`` both CSVs (and ``events.jsonl``) are first cut back to the rows of
the steps the checkpoint holds, then appended to: rows a crashed run wrote after its
last checkpoint are dropped, as TensorBoard's are (``purge_step``), so one file
covers the whole run once.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

EPISODE_FIELDS = [
    "step",
    "episode",
    "env",
    "scenario",
    "return",
    "track",
    "align",
    "penalty",
    "length",
    "visible_steps",
    "value_error",
    "terminated",
]
TRAIN_FIELDS = [
    "step",
    "wall_s",
    "updates",
    "critic_loss",
    "actor_loss",
    "steps_per_s",
    "updates_per_s",
    "noise_sigma",
    "buffer",
]


class RunLog:
    def __init__(self, out: Path, tensorboard: bool = True, resume_step: int | None = None) -> None:
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        if resume_step is not None:
            for name in ("episodes.csv", "train.csv"):
                _cut_csv(self.out / name, resume_step)
            _cut_jsonl(self.out / "events.jsonl", resume_step)
        self._files = {
            "episode": self._open("episodes.csv", EPISODE_FIELDS),
            "train": self._open("train.csv", TRAIN_FIELDS),
        }
        self._events = open(self.out / "events.jsonl", "a")  # noqa: SIM115
        self._tb: Any = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self._tb = SummaryWriter(str(self.out / "tb"), purge_step=purge)

    def _open(self, name: str, fields: list[str]) -> tuple[Any, csv.DictWriter[str]]:
        path = self.out / name
        new = not path.exists() or path.stat().st_size == 0
        f = open(path, "a", newline="")  # noqa: SIM115
        writer = csv.DictWriter(f, fieldnames=fields)
        if new:
            writer.writeheader()
        return f, writer

    def row(self, kind: str, values: dict[str, Any]) -> None:
        f, writer = self._files[kind]
        writer.writerow(values)
        f.flush()
        if self._tb is not None:
            step = int(values["step"])
            for key, value in values.items():
                if key != "step" and isinstance(value, int | float) and not isinstance(value, bool):
                    self._tb.add_scalar(f"{kind}/{key}", value, step)

    def event(self, values: dict[str, Any]) -> None:
        self._events.write(json.dumps(values) + "\n")
        self._events.flush()

    def close(self) -> None:
        for f, _ in self._files.values():
            f.close()
        self._events.close()
        if self._tb is not None:
            self._tb.close()


def _cut_csv(path: Path, last_step: int) -> None:
    """Keep the header and the rows of steps up to ``last_step``."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    column = rows[0].index("step")
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[column]) <= last_step]
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(kept)
    tmp.replace(path)


def _cut_jsonl(path: Path, last_step: int) -> None:
    if not path.exists():
        return
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    kept = [line for line in lines if json.loads(line).get("step", 0) <= last_step]
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(line + "\n" for line in kept))
    tmp.replace(path)
