"""The detector's one-cycle schedule: torch's curve to the float, and refitted on time."""

from __future__ import annotations

import pytest
import torch

from detector_service.schedule import (
    BETA1_RANGE,
    END_DIVISOR,
    FIT_AFTER_FRACTION,
    START_DIVISOR,
    WARMUP_FRACTION,
    OneCycle,
    fit_to_time,
    one_cycle_at,
)


def _adamw() -> torch.optim.AdamW:
    return torch.optim.AdamW([torch.nn.Parameter(torch.zeros(3))], lr=1.0)


@pytest.mark.parametrize("total", [2, 11, 60, 469])
def test_the_cycle_is_torchs_one_cycle_to_the_float(total: int) -> None:
    """So a run the time limit does not shorten trains exactly as the shipped recipe did."""
    reference = _adamw()
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        reference, max_lr=3e-3, total_steps=total, pct_start=WARMUP_FRACTION
    )
    ours = _adamw()
    schedule = OneCycle(ours, 3e-3, total)
    for step in range(total):
        schedule.set(step)
        assert ours.param_groups[0]["lr"] == reference.param_groups[0]["lr"], step
        assert ours.param_groups[0]["betas"] == reference.param_groups[0]["betas"], step
        if step < total - 1:
            reference.step()
            scheduler.step()


def test_a_shortened_cycle_still_ends_annealed() -> None:
    optimiser = _adamw()
    schedule = OneCycle(optimiser, 3e-3, 1000)
    schedule.set(300)
    mid_lr = optimiser.param_groups[0]["lr"]
    schedule.fit(200)
    schedule.fit(400)  # lengthened back, as the speed recovers ...
    assert schedule.total_steps == 400
    schedule.fit(5000)  # ... but never past the planned length
    assert schedule.total_steps == 1000
    schedule.fit(400)
    schedule.set(399)
    end_lr, end_beta = one_cycle_at(999, 1000, 3e-3)
    assert optimiser.param_groups[0]["lr"] == pytest.approx(end_lr)
    assert end_lr == pytest.approx(3e-3 / START_DIVISOR / END_DIVISOR)
    assert optimiser.param_groups[0]["betas"][0] == pytest.approx(end_beta)
    assert end_beta == pytest.approx(BETA1_RANGE[1])
    assert mid_lr > 100 * end_lr
    peak, low_beta = one_cycle_at(round(WARMUP_FRACTION * 400) - 1, 400, 3e-3)
    assert (peak, low_beta) == pytest.approx((3e-3, BETA1_RANGE[0]))


def test_fit_to_time_ends_the_cycle_by_the_budget() -> None:
    assert fit_to_time(100, 10.0, 60.0) == 600  # 10 steps/s for 50 s more
    assert fit_to_time(100, 61.0, 60.0) == 101  # over the budget: one more step
    assert fit_to_time(0, 0.0, 60.0) is None
    # In the first tenth of the budget the speed so far says too little to refit on.
    assert FIT_AFTER_FRACTION == 0.1
    assert fit_to_time(10, 5.9, 60.0) is None
    assert fit_to_time(10, 6.0, 60.0) == 100
    with pytest.raises(ValueError, match="total_steps"):
        OneCycle(_adamw(), 1e-3, 0)
