"""Atomic checkpoint files: a crash (or a full disk) mid-write never leaves a torn one.

The file is written beside its final name, flushed to disk, then renamed over it in
one step (``os.replace`` is atomic on POSIX): a reader sees the old checkpoint or
the new one, never half of either. If the write fails, the old file is untouched
and the error names the path.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch


class CheckpointError(Exception):
    """A checkpoint could not be written or read."""


def save_atomic(obj: Any, path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise CheckpointError(f"could not write checkpoint {path}: {exc}") from exc
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load(path: Path, weights_only: bool = False) -> Any:
    """``weights_only``: refuse anything but tensors and plain data (files from others).

    The trainer's own checkpoints hold numpy arrays and RNG states, which need the
    full unpickler; policy files a user is handed are loaded with ``weights_only``.
    """
    try:
        return torch.load(Path(path), map_location="cpu", weights_only=weights_only)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as exc:
        raise CheckpointError(f"could not read checkpoint {path}: {exc}") from exc
