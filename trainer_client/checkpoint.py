"""Atomic checkpoint files: a crash (or a full disk) mid-write never leaves a torn one.

The file is written beside its final name, flushed to disk, then renamed over it in
one step (``os.replace`` is atomic on POSIX): a reader sees the old checkpoint or
the new one, never half of either. If the write fails, the old file is untouched
and the error names the path.
"""

from __future__ import annotations

import errno
import os
import pickle
from pathlib import Path
from typing import Any, BinaryIO, cast

import torch


class CheckpointError(Exception):
    """A checkpoint could not be written or read."""


class _WriteAll:
    """An unbuffered file whose ``write`` writes every byte or raises the ``OSError``.

    Why: when the disk fills in the middle of a write, ``write(2)`` first writes what
    fits and returns the short count; only the next call fails with ENOSPC (or EFBIG).
    torch.save ignores short counts and reports a RuntimeError about zip positions
    instead, so a full disk would read as a torch bug. Writing the rest here reaches
    the real error, which ``CheckpointError`` then names.
    """

    def __init__(self, raw: BinaryIO) -> None:
        self._raw = raw

    def write(self, data: Any) -> int:
        view = memoryview(data).cast("B")
        done = 0
        while done < len(view):
            written = self._raw.write(view[done:])
            if not written:
                raise OSError(errno.EIO, "the file accepted no bytes")
            done += written
        return done

    def flush(self) -> None:
        self._raw.flush()


def save_atomic(obj: Any, path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb", buffering=0) as f:
            torch.save(obj, cast(BinaryIO, _WriteAll(f)))  # torch calls only write, flush
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:
        tmp.unlink(missing_ok=True)
        # torch re-raises a failed write as a RuntimeError once its zip trailer fails
        # too; the OSError it met first (ENOSPC, EFBIG) is the one to report.
        reason = exc.__context__ if isinstance(exc.__context__, OSError) else exc
        raise CheckpointError(f"could not write checkpoint {path}: {reason}") from exc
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
