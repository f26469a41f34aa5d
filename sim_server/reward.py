"""The paper's reward (eq. 4-9, Table 1) exactly as SPEC §2 defines it.

R = alpha * R_track + beta * R_align + gamma * R_penalty, where
R_align falls linearly from +10 at the image centre to -150 at 200 px off it,
R_track rises linearly from -100 at perimeter 0 to +5 at a 200 px perimeter,
R_penalty is -50 on each step closer than the safety distance and -250 once
when the intruder has been out of view for T_max steps. Pixel lengths are in
640x480 pixels: other resolutions are scaled by the ratio of image diagonals.
"""

from __future__ import annotations

import math

from shared_schemas.config import RewardConfig
from shared_schemas.sim import RewardTerms
from sim_server.camera import PixelBox


def _ramp(value: float, start: float, end: float, span: float) -> float:
    """Linear from ``start`` at 0 to ``end`` at ``span``, flat beyond."""
    frac = min(max(value / span, 0.0), 1.0)
    return start + (end - start) * frac


class Reward:
    def __init__(self, config: RewardConfig, width: int, height: int) -> None:
        self.config = config
        self.scale = math.hypot(config.reference_width, config.reference_height) / math.hypot(
            width, height
        )
        self.cx = width / 2.0
        self.cy = height / 2.0

    def terms(self, box: PixelBox | None, too_close: bool, lost_limit_hit: bool) -> RewardTerms:
        """The three terms and the total for one step; ``box`` None = not seen."""
        c = self.config
        if box is None:
            align, track = c.align_worst, c.track_worst
        else:
            x0, y0, x1, y1 = box
            d = math.hypot((x0 + x1) / 2.0 - self.cx, (y0 + y1) / 2.0 - self.cy) * self.scale
            perimeter = 2.0 * ((x1 - x0) + (y1 - y0)) * self.scale
            align = _ramp(d, c.align_best, c.align_worst, c.align_range_px)
            track = _ramp(perimeter, c.track_worst, c.track_best, c.track_range_px)
        penalty = (c.too_close_penalty if too_close else 0.0) + (
            c.lost_penalty if lost_limit_hit else 0.0
        )
        total = c.alpha_track * track + c.beta_align * align + c.gamma_penalty * penalty
        return RewardTerms.model_construct(track=track, align=align, penalty=penalty, total=total)
