"""The PID baseline: a visual servo on the same (history, 8) state the policy sees.

Three PID loops, each on one number read off the intruder's box (normalised image
coordinates, x right, y down):

- **yaw rate** from the horizontal error of the box centre, ``e_x = x_c - 0.5``
  (target right of centre, ``e_x > 0``, turns right: a negative, clockwise command);
- **climb** from the vertical error, ``e_y = y_c - 0.5`` (target low, ``e_y > 0``,
  descends);
- **forward speed** from the range the box's size implies,
  ``r = size_at_1m / size`` with ``size = width + aspect * height`` (proportional to
  the box perimeter the reward scores), against a following distance. The integral
  term is what holds a 5-10 m/s cruise once the range error is gone.

Derivatives are least-squares slopes over the newest visible rows of the stacked
history (so a lost row does not produce a spike), integrals only run while the
target is seen and are clamped (anti-windup: a hard limit, and no integration in a
direction the saturated output cannot follow). When the target is lost the
controller searches like a fair opponent would: it turns toward the side the
target was last seen on, climbs toward where it was last seen, and lets its
forward speed decay from what it was flying.

Everything is numpy and vectorised over the N envs of a batch; per-env memory
(integrals, last-seen errors, last command) lives in arrays indexed by env.
Gains were tuned by ``trainer_client.pid_tuning`` (see ``PIDConfig``).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

BOX = slice(0, 4)
G = 9.81


class PIDGains(BaseModel):
    """One PID loop: ``u = kp e + ki ∫e dt + kd de/dt``, in action units ([-1, 1])."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kp: float = Field(0.0, description="proportional gain, action per unit error")
    ki: float = Field(0.0, ge=0.0, description="integral gain, action per (unit error · s)")
    kd: float = Field(0.0, description="derivative gain, action per (unit error / s)")
    integral_limit: float = Field(
        0.5,
        ge=0.0,
        description="largest |ki ∫e dt|, in action units: caps what the integral can "
        "command so a long-lost or saturated loop cannot wind up",
    )


class PIDConfig(BaseModel):
    """Gains and behaviour of ``PIDController``; the defaults are the tuned ones.

    Tuned by ``python -m trainer_client.pid_tuning --budget 70 --episodes 2
    --max-steps 600 --out runs/pid_tuning`` (coordinate search from hand-set gains;
    8 training scenarios x 2 episodes on tuning seeds from ``SeedSequence(424242)``,
    disjoint from evaluation's; 6 min on one CPU core): mean tracking accuracy
    0.910 -> 0.970 on the tuning episodes. It kept yaw ki 0.2 -> 0.4, yaw kd 0.3 -> 0.6,
    climb kd 0.2 -> 0.4 and forward kd 0.05 -> 0.025. On 16 held-out episodes of 1500
    steps (seeds from ``SeedSequence(20240601)``): 0.899 -> 0.908.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    dt: float = Field(0.1, gt=0.0, description="control step, s: the spacing of history rows")
    yaw: PIDGains = Field(
        PIDGains(kp=2.0, ki=0.4, kd=0.6, integral_limit=0.3),
        description="yaw rate (CCW +) from the box centre's horizontal error",
    )
    climb: PIDGains = Field(
        PIDGains(kp=2.0, ki=0.2, kd=0.4, integral_limit=0.3),
        description="vertical speed (up +) from the box centre's vertical error",
    )
    forward: PIDGains = Field(
        PIDGains(kp=0.05, ki=0.02, kd=0.025, integral_limit=0.8),
        description="forward speed from the range error in metres (range - target)",
    )
    lateral_gain: float = Field(
        0.0,
        description="sideways speed (left +) from the horizontal error, P only: "
        "strafing toward the target helps on tight circles; 0 flies pure pursuit",
    )
    target_distance_m: float = Field(
        10.0,
        gt=0.0,
        description="following distance. Fixed by hand, not tuned: visibility alone "
        "rewards hanging far back, and mid spawn range (8-18 m) keeps the box large",
    )
    size_at_1m: float = Field(
        0.48,
        gt=0.0,
        description="box size (width + aspect x height, normalised) times range, m: "
        "measured on the default 80 deg, 640x480 camera; turns size into metres",
    )
    aspect: float = Field(0.75, gt=0.0, description="image height / width")
    max_range_error_m: float = Field(
        40.0, gt=0.0, description="range errors are clipped here, so a tiny box is not a huge one"
    )
    forward_min: float = Field(
        -0.3, ge=-1.0, le=1.0, description="lowest forward command: how hard it may back off"
    )
    accel_compensation: float = Field(
        1.0,
        ge=0.0,
        description="weight of the forward acceleration (from the history's v_x) in the "
        "pitch estimate; 0 keeps only the steady drag pitch",
    )
    drag_per_mps2: float = Field(
        0.012,
        ge=0.0,
        description="chaser's drag deceleration per (m/s)², m/s² (drag 0.018 N/(m/s)², "
        "1.5 kg): the pitch it holds to cruise",
    )
    focal_y: float = Field(
        0.795,
        gt=0.0,
        description="focal length over image height (0.5 / (aspect tan(hfov / 2)), 80 deg "
        "camera): turns a pitch angle into an image-y shift",
    )
    forward_slew: float = Field(
        0.05,
        gt=0.0,
        le=2.0,
        description="largest change of the forward command per step: gentle speed "
        "changes keep the pitch, and so the camera, from swinging the box out of view",
    )
    forward_smoothing: float = Field(
        0.3,
        gt=0.0,
        le=1.0,
        description="first-order low-pass on the forward command (1 = none), for the "
        "same reason as forward_slew",
    )
    derivative_window: int = Field(
        3, ge=2, description="newest history rows the angle loops' slopes are fitted over"
    )
    range_window: int = Field(
        5,
        ge=2,
        description="newest history rows the range loop averages and fits its slope over",
    )
    search_yaw_gain: float = Field(
        3.0,
        ge=0.0,
        description="lost: yaw rate per unit of the last-seen horizontal error "
        "(a target that left at the edge, |e_x| ~ 0.5, gets the full search rate)",
    )
    search_yaw_max: float = Field(
        0.7, ge=0.0, le=1.0, description="lost: largest search yaw rate command"
    )
    search_climb_gain: float = Field(
        2.0, ge=0.0, description="lost: climb per unit of the last-seen vertical error"
    )
    search_forward_decay: float = Field(
        0.97,
        ge=0.0,
        le=1.0,
        description="lost: the forward command is the last one times this per lost step",
    )


def _visible(boxes: np.ndarray) -> np.ndarray:
    """Rows whose box is a real (finite, non-empty) box; the env sends zeros when unseen."""
    finite = np.isfinite(boxes).all(axis=-1)
    safe = np.where(np.isfinite(boxes), boxes, 0.0)
    return finite & (safe[..., 2] > safe[..., 0]) & (safe[..., 3] > safe[..., 1])


class PIDController:
    """A visual-servo PID on the policy's observation; implements ``Controller``."""

    def __init__(self, config: PIDConfig | None = None, name: str = "pid") -> None:
        self.config = config or PIDConfig()
        self.name = name
        self._n = 0
        self._integral = np.zeros((0, 3))  # ∫e dt of (e_x, e_y, range error)
        self._last_error = np.zeros((0, 2))  # last-seen (e_x, e_y)
        self._last_action = np.zeros((0, 4))
        self._gains = (self.config.yaw, self.config.climb, self.config.forward)

    # ---- per-env memory ------------------------------------------------------------------

    def _ensure(self, n: int) -> None:
        if n <= self._n:
            return
        grow = n - self._n
        self._integral = np.concatenate([self._integral, np.zeros((grow, 3))])
        self._last_error = np.concatenate([self._last_error, np.zeros((grow, 2))])
        self._last_action = np.concatenate([self._last_action, np.zeros((grow, 4))])
        self._n = n

    def value(self, states: np.ndarray, actions: np.ndarray) -> None:
        """A PID has no critic: no value estimates."""
        return None

    def reset(self, env: int) -> None:
        """A new episode in env slot ``env``: forget only that slot's memory."""
        self._ensure(env + 1)
        self._integral[env] = 0.0
        self._last_error[env] = 0.0
        self._last_action[env] = 0.0

    @property
    def integral(self) -> np.ndarray:
        """A copy of the integrals ∫e dt, one row (e_x, e_y, range error) per env."""
        return self._integral[: self._n].copy()

    # ---- the errors ----------------------------------------------------------------------

    def _errors(self, states: np.ndarray) -> np.ndarray:
        """(e_x, level e_y, range error in m) per row; meaningful only on visible rows.

        A quadrotor pitches nose-down to speed up and to hold a cruise against drag, and
        its camera with it, so the target looks higher than it is. The pitch is estimated
        from the history's v_x, ``tan θ = (a_x + drag v_x |v_x|) / g``, and e_y is taken
        back to what a level camera would see.
        """
        c = self.config
        b = np.where(np.isfinite(states[..., BOX]), states[..., BOX], 0.0)
        vx = np.clip(np.where(np.isfinite(states[..., 4]), states[..., 4], 0.0), -50.0, 50.0)
        ax = np.diff(vx, axis=-1, prepend=vx[..., :1]) / c.dt
        pitch = np.arctan((c.accel_compensation * ax + c.drag_per_mps2 * vx * np.abs(vx)) / G)
        ex = (b[..., 0] + b[..., 2]) / 2.0 - 0.5
        ey_seen = (b[..., 1] + b[..., 3]) / 2.0 - 0.5
        elevation = np.arctan(-ey_seen / c.focal_y) - pitch  # above the horizon, rad
        ey = -c.focal_y * np.tan(np.clip(elevation, -1.2, 1.2))
        size = (b[..., 2] - b[..., 0]) + c.aspect * (b[..., 3] - b[..., 1])
        rng = c.size_at_1m / np.maximum(size, 1e-6)
        er = np.clip(rng - c.target_distance_m, -c.target_distance_m, c.max_range_error_m)
        return np.stack([ex, ey, er], axis=-1)

    def _fit(
        self, errors: np.ndarray, seen: np.ndarray, window: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean and least-squares slope de/dt over the newest ``window`` rows that were seen."""
        e = errors[:, -window:]  # (N, w, k)
        m = seen[:, -window:].astype(np.float64)[..., None]  # (N, w, 1)
        t = (np.arange(e.shape[1], dtype=np.float64) * self.config.dt)[None, :, None]
        count = m.sum(axis=1, keepdims=True)
        safe = np.maximum(count, 1.0)
        t_mean = (m * t).sum(axis=1, keepdims=True) / safe
        e_mean = (m * e).sum(axis=1, keepdims=True) / safe
        var = (m * (t - t_mean) ** 2).sum(axis=1)
        cov = (m * (t - t_mean) * (e - e_mean)).sum(axis=1)
        ok = count[:, 0] >= 2  # (N, 1)
        return e_mean[:, 0], np.where(ok, cov / np.maximum(var, 1e-12), 0.0)

    # ---- acting --------------------------------------------------------------------------

    def act(self, states: np.ndarray) -> np.ndarray:
        """Actions (N, 4) in [-1, 1] for a batch of states (N, history, 8)."""
        c = self.config
        s = np.asarray(states, dtype=np.float64)
        if s.ndim == 2:
            s = s[None]
        n = s.shape[0]
        self._ensure(n)
        boxes = s[..., BOX]
        seen = _visible(boxes)  # (N, H)
        errors = self._errors(s)  # (N, H, 3)
        now_seen = seen[:, -1]
        e = errors[:, -1].copy()  # (N, 3)
        _, de = self._fit(errors, seen, c.derivative_window)
        # The range read off the box size jitters with both drones' attitudes: its
        # loop sees the mean and the slope over a longer window.
        e[:, 2], de[:, 2] = (x[:, 2] for x in self._fit(errors, seen, c.range_window))

        integral = self._integral[:n]
        limits = np.array([g.integral_limit for g in self._gains])
        kp = np.array([g.kp for g in self._gains])
        ki = np.array([g.ki for g in self._gains])
        kd = np.array([g.kd for g in self._gains])
        # Signs: a target right of centre (e_x > 0) wants a clockwise (negative) yaw
        # rate, a low target (e_y > 0) a descent, a far one (range error > 0) speed.
        sign = np.array([-1.0, -1.0, 1.0])
        lo = np.array([-1.0, -1.0, c.forward_min])

        def output(i_state: np.ndarray) -> np.ndarray:
            return sign * (kp * e + ki * i_state + kd * de)

        # Anti-windup: integrate only while seen, and not further into a saturated output.
        trial = integral + e * c.dt
        raw = output(trial)
        pushing_out = ((raw > 1.0) & (sign * e > 0)) | ((raw < lo) & (sign * e < 0))
        step = now_seen[:, None] & ~pushing_out & np.isfinite(trial)
        integral = np.where(step, trial, integral)
        cap = np.where(ki > 0, limits / np.where(ki > 0, ki, 1.0), 0.0)
        integral = np.clip(integral, -cap, cap)
        self._integral[:n] = integral
        u = np.clip(output(integral), lo, 1.0)  # (N, 3): yaw, climb, forward

        previous = self._last_action[:n, 0]
        tracked = np.empty((n, 4))
        smooth = previous + c.forward_smoothing * (u[:, 2] - previous)
        tracked[:, 0] = np.clip(smooth, previous - c.forward_slew, previous + c.forward_slew)
        tracked[:, 1] = -c.lateral_gain * e[:, 0]
        tracked[:, 2] = u[:, 1]
        tracked[:, 3] = u[:, 0]

        # Remember the newest seen errors (from the history, so it holds after a reset too).
        any_seen = np.asarray(seen.any(axis=1))
        newest = seen.shape[1] - 1 - np.argmax(seen[:, ::-1], axis=1)
        last_seen_error = errors[np.arange(n), newest, :2]
        self._last_error[:n] = np.where(any_seen[:, None], last_seen_error, self._last_error[:n])

        last_ex, last_ey = self._last_error[:n, 0], self._last_error[:n, 1]
        search = np.empty((n, 4))
        search[:, 0] = self._last_action[:n, 0] * c.search_forward_decay
        search[:, 1] = 0.0
        search[:, 2] = np.clip(-c.search_climb_gain * last_ey, -1.0, 1.0)
        search[:, 3] = np.clip(-c.search_yaw_gain * last_ex, -c.search_yaw_max, c.search_yaw_max)

        action = np.where(now_seen[:, None], tracked, search)
        action = np.clip(np.nan_to_num(action, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
        self._last_action[:n] = action
        return action
