"""The detector's learning-rate schedule: one cycle, which a time limit can refit.

torch's ``OneCycleLR`` fixes its length when it is built. A run that hits its time limit
on a slow machine then stops where the learning rate is still high, before the cosine
has annealed. Measured: ``make detector``'s recipe on textured data, stopped by
``--max-minutes`` at 80 % of its schedule, scored 71.6 % on the mixed test split
against the 82.0 % of the same recipe run to the end. ``OneCycle`` draws the same
curve (the same formulas and defaults, so a run that fits its limit trains exactly as
before) but can be refitted while it runs, so a time limit ends the cycle early
instead of cutting it.

The refit goes both ways, up to the planned length. When it could only shorten, one
slow spell decided the whole run: the same recipe, slowed to 40 images/s for its
second epoch by other work on the machine and at 53-54 afterwards, had its cycle fixed
at 6 718 steps then and ended at 68 of its 90 minutes.

Nor is the cycle fitted in a run's first tenth of its time limit. A run's first minutes
are not its speed, and a cycle fitted then to a slow start makes the run depend on the
machine: ``make detector``'s 60-epoch run, on the 2-core machine, needed 273 images/s
for its 28 140 steps and went at 379 over the whole run (289 in its first epoch), but
its first steps went slower; fitted from its 50th step on, its cycle was shortened to
26 269 steps early in the first epoch and lengthened back later, so it followed a
curve no other run repeats.
From a tenth of the limit on, a cycle that still cannot end in time is fitted as before.
"""

from __future__ import annotations

import math

import torch

WARMUP_FRACTION = 0.1
"""Share of the steps spent rising to the peak rate (the detector recipe's)."""
START_DIVISOR = 25.0
"""The rate starts at the peak over this (torch's ``div_factor``)."""
END_DIVISOR = 1e4
"""The rate ends at the start rate over this (torch's ``final_div_factor``)."""
BETA1_RANGE = (0.85, 0.95)
"""Adam's β1 falls to the low value as the rate rises, and climbs back as it anneals."""
FIT_EVERY_STEPS = 50
"""How often ``fit_to_time`` is asked, by the training loop."""
FIT_AFTER_FRACTION = 0.1
"""Share of the time limit that passes before ``fit_to_time`` refits the cycle."""


class OneCycle:
    """Sets the rate and β1 of every parameter group of an Adam-style optimiser per step."""

    def __init__(self, optimiser: torch.optim.Optimizer, peak_lr: float, total_steps: int):
        if total_steps < 1:
            raise ValueError(f"total_steps must be at least 1, got {total_steps}")
        self.optimiser = optimiser
        self.peak_lr = peak_lr
        self.planned_steps = total_steps
        self.total_steps = total_steps
        self.set(0)

    def fit(self, total_steps: int) -> None:
        """End the cycle after ``total_steps`` instead, at most the planned length.

        Refitted every ``FIT_EVERY_STEPS`` from a smooth estimate of the speed, the
        length moves a little at a time, and so does the rate at the current step.
        """
        self.total_steps = max(1, min(self.planned_steps, total_steps))

    def set(self, step: int) -> None:
        """Put the optimiser at ``step``'s rate and β1."""
        lr, beta1 = one_cycle_at(step, self.total_steps, self.peak_lr)
        for group in self.optimiser.param_groups:
            group["lr"] = lr
            group["betas"] = (beta1, *group["betas"][1:])


def one_cycle_at(step: int, total_steps: int, peak_lr: float) -> tuple[float, float]:
    """The rate and β1 at ``step`` of a ``total_steps`` cycle.

    The phase boundaries and cosine are torch's ``OneCycleLR`` ones, to the float, so
    ``tests/test_detector_schedule.py`` can hold the two equal.
    """
    start_lr = peak_lr / START_DIVISOR
    end_lr = start_lr / END_DIVISOR
    low_beta, high_beta = BETA1_RANGE
    warmup_end = float(WARMUP_FRACTION * total_steps) - 1
    last = total_steps - 1
    if warmup_end > 0.0 and step <= warmup_end:  # a cycle of 10 steps or fewer: no warmup
        pct = step / warmup_end
        return _cosine(start_lr, peak_lr, pct), _cosine(high_beta, low_beta, pct)
    pct = (step - warmup_end) / (last - warmup_end)
    return _cosine(peak_lr, end_lr, pct), _cosine(low_beta, high_beta, pct)


def fit_to_time(steps_done: int, elapsed_s: float, budget_s: float) -> int | None:
    """The total steps that end by ``budget_s`` at the speed so far.

    None (keep the cycle) before any step, and before ``FIT_AFTER_FRACTION`` of the
    budget has passed.
    """
    if steps_done < 1 or elapsed_s <= 0.0 or elapsed_s < FIT_AFTER_FRACTION * budget_s:
        return None
    return steps_done + max(1, int((budget_s - elapsed_s) * steps_done / elapsed_s))


def _cosine(start: float, end: float, pct: float) -> float:
    return end + (start - end) / 2.0 * (math.cos(math.pi * pct) + 1)
