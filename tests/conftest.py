"""Fixtures more than one test module needs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from detector_service.model import CenterNet, save_weights


@pytest.fixture(scope="module")
def fresh_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A freshly initialised (seeded) detector: its boxes are noise, its plumbing real.

    An untrained head scores every cell near its 0.01 prior, so a threshold of 0.005
    yields boxes and the default 0.3 yields none.
    """
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("detector") / "fresh.pt"
    save_weights(path, CenterNet())
    return path
