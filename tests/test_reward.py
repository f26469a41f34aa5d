"""Reward terms at known boxes (SPEC §2)."""

from __future__ import annotations

import pytest

from shared_schemas.config import RewardConfig
from sim_server.reward import Reward

CENTRED_BIG = (270.0, 190.0, 370.0, 290.0)  # centre (320, 240), perimeter 400 px


def test_centred_large_box_gets_the_best_terms() -> None:
    terms = Reward(RewardConfig(), 640, 480).terms(CENTRED_BIG, False, False)
    assert terms.align == pytest.approx(10.0)
    assert terms.track == pytest.approx(5.0)
    assert terms.penalty == 0.0
    assert terms.total == pytest.approx(0.4 * 5.0 + 0.4 * 10.0)


def test_linear_ramps_between_the_table_1_ends() -> None:
    reward = Reward(RewardConfig(), 640, 480)
    # centre 100 px right of the image centre, 20x30 box: d = 100, P = 100
    terms = reward.terms((410.0, 225.0, 430.0, 255.0), False, False)
    assert terms.align == pytest.approx(10.0 + (-160.0) * 0.5)
    assert terms.track == pytest.approx(-100.0 + 105.0 * 0.5)
    far = reward.terms((600.0, 10.0, 610.0, 20.0), False, False)
    assert far.align == pytest.approx(-150.0)


def test_not_seen_takes_the_lowest_values_and_penalties_add() -> None:
    reward = Reward(RewardConfig(), 640, 480)
    lost = reward.terms(None, True, True)
    assert (lost.align, lost.track, lost.penalty) == (-150.0, -100.0, -300.0)
    assert lost.total == pytest.approx(0.4 * -100.0 + 0.4 * -150.0 + 0.2 * -300.0)
    close = reward.terms(CENTRED_BIG, True, False)
    assert close.penalty == -50.0


def test_other_resolutions_scale_by_the_diagonal() -> None:
    full = Reward(RewardConfig(), 640, 480).terms((410.0, 225.0, 430.0, 255.0), False, False)
    half = Reward(RewardConfig(), 320, 240).terms((205.0, 112.5, 215.0, 127.5), False, False)
    assert half.align == pytest.approx(full.align)
    assert half.track == pytest.approx(full.track)
