"""Configuration of one chase environment, as it travels on the wire.

Every constant of the task (paper Table 1, SPEC §2) lives in these models, so a
trainer, a sim server and a report always agree on what a number means. Every
field has a default: ``POST /v1/envs`` with ``{}`` gives the paper's setting.
"""

from __future__ import annotations

from enum import StrEnum
from itertools import pairwise
from typing import Annotated, Literal, Self

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
"""A float that refuses NaN and ±inf, so a bad number is a 422, not a crashed env."""


Scenery = Literal["plain", "textured"]
"""How the world looks to the camera: flat colours, or procedural textures on them."""


HTTP_URL_PATTERN = r"^https?://[!-.0-~]+(/[!-~]*)?$"
"""An http(s) base URL: a host of printable ASCII without ``/``, then an optional path.

Spelled as ASCII ranges, not ``\\s`` or ``.``, because the OpenAPI document's regex
dialect (ECMA-262) and pydantic's (Rust) disagree on what those match: U+0085 is
whitespace to one and not the other, so a URL the document allowed was refused.
"""


class WireModel(BaseModel):
    """Base of every model on the wire: unknown fields are errors, not silently dropped."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ScenarioName(StrEnum):
    """Intruder behaviours of paper §5.3, plus ``custom``, ``mixed`` and ``any``."""

    STRAIGHT = "straight"
    ZIGZAG = "zigzag"
    CIRCULAR = "circular"
    SINUSOIDAL = "sinusoidal"
    RANDOM = "random"
    HIGH_SPEED = "high_speed"
    VARYING_SPEED = "varying_speed"
    OCCLUSION = "occlusion"
    CUSTOM = "custom"
    MIXED = "mixed"
    ANY = "any"


TRAINING_SCENARIOS: tuple[ScenarioName, ...] = (
    ScenarioName.STRAIGHT,
    ScenarioName.ZIGZAG,
    ScenarioName.CIRCULAR,
    ScenarioName.SINUSOIDAL,
    ScenarioName.RANDOM,
    ScenarioName.HIGH_SPEED,
    ScenarioName.VARYING_SPEED,
    ScenarioName.OCCLUSION,
)
"""The named behaviours ``any`` draws from, one per episode (paper §5.1)."""

MIXED_SCHEDULE: tuple[tuple[ScenarioName, float, int], ...] = (
    (ScenarioName.STRAIGHT, 5.0, 2000),
    (ScenarioName.ZIGZAG, 5.0, 6000),
    (ScenarioName.SINUSOIDAL, 5.0, 10000),
    (ScenarioName.ZIGZAG, 10.0, 12000),
    (ScenarioName.VARYING_SPEED, 0.0, 14000),
    (ScenarioName.RANDOM, 0.0, 17500),
)
"""Paper §6.5's evaluation track: (behaviour, speed or 0 for the range, end step)."""
MIXED_STEPS = MIXED_SCHEDULE[-1][2]


class Waypoint(WireModel):
    """A timed point of a ``custom`` intruder path, world frame (x east, y north, z up)."""

    t: FiniteFloat = Field(ge=0.0, description="time since episode start, s")
    x: FiniteFloat = Field(ge=-1e5, le=1e5, description="m")
    y: FiniteFloat = Field(ge=-1e5, le=1e5, description="m")
    z: FiniteFloat = Field(ge=0.5, le=1e4, description="altitude above ground, m")


def check_waypoints(waypoints: list[Waypoint]) -> list[Waypoint]:
    """A custom path needs two points and strictly increasing times to interpolate."""
    if len(waypoints) < 2:
        raise ValueError("a custom path needs at least 2 waypoints")
    times = [w.t for w in waypoints]
    if any(b <= a for a, b in pairwise(times)):
        raise ValueError("waypoint times must be strictly increasing")
    return waypoints


Waypoints = Annotated[list[Waypoint], AfterValidator(check_waypoints), Field(max_length=10_000)]
"""A usable custom path: at least two points, times strictly increasing."""


class CameraConfig(WireModel):
    """The chaser's forward-looking pinhole camera (square pixels)."""

    width: int = Field(640, ge=16, le=1920, description="image width, px")
    height: int = Field(480, ge=16, le=1440, description="image height, px")
    hfov_deg: FiniteFloat = Field(80.0, ge=20.0, le=150.0, description="horizontal FOV")
    tilt_deg: FiniteFloat = Field(
        0.0, ge=-60.0, le=60.0, description="camera pitch above the body's x axis"
    )
    renderer: Literal["tiny", "egl"] = Field(
        "tiny",
        description="TinyRenderer (CPU, always there) or EGL (needs libEGL; "
        "faster from 320x240 up)",
    )


class RewardConfig(WireModel):
    """Paper eq. (4)-(9) with Table 1's constants, defined exactly in SPEC §2.

    Pixel distances are given at the reference resolution (640x480) and scaled
    by the image diagonal when the camera uses another resolution.
    """

    alpha_track: FiniteFloat = 0.4
    beta_align: FiniteFloat = 0.4
    gamma_penalty: FiniteFloat = 0.2
    align_best: FiniteFloat = Field(10.0, description="R_align at d = 0 px")
    align_worst: FiniteFloat = Field(-150.0, description="R_align at d >= align_range_px")
    align_range_px: FiniteFloat = Field(200.0, gt=0.0)
    track_worst: FiniteFloat = Field(-100.0, description="R_track at perimeter 0")
    track_best: FiniteFloat = Field(5.0, description="R_track at perimeter >= track_range_px")
    track_range_px: FiniteFloat = Field(200.0, gt=0.0)
    safety_distance_m: FiniteFloat = Field(2.0, ge=0.0)
    too_close_penalty: FiniteFloat = Field(-50.0, description="rho_1, each step too close")
    lost_penalty: FiniteFloat = Field(-250.0, description="rho_2, once, then terminate")
    reference_width: int = Field(640, gt=0)
    reference_height: int = Field(480, gt=0)


class ActionLimits(WireModel):
    """How the policy's [-1, 1]^4 maps onto the flight controller's setpoint."""

    max_forward_mps: FiniteFloat = Field(15.0, gt=0.0, le=30.0)
    max_lateral_mps: FiniteFloat = Field(6.0, gt=0.0, le=30.0)
    max_vertical_mps: FiniteFloat = Field(3.0, gt=0.0, le=10.0)
    max_yaw_rate_dps: FiniteFloat = Field(90.0, gt=0.0, le=360.0)
    max_setpoint_change_mps: FiniteFloat = Field(
        2.0,
        gt=0.0,
        le=30.0,
        description="paper's (-2, 2) m/s clip: largest change of each velocity "
        "setpoint component per control step",
    )


class SpawnConfig(WireModel):
    """Where an episode starts: the intruder always in the chaser's view."""

    min_distance_m: FiniteFloat = Field(8.0, ge=3.0, le=200.0)
    max_distance_m: FiniteFloat = Field(18.0, ge=3.0, le=200.0)
    min_altitude_m: FiniteFloat = Field(12.0, ge=2.0, le=500.0)
    max_altitude_m: FiniteFloat = Field(20.0, ge=2.0, le=500.0)
    max_bearing_deg: FiniteFloat = Field(
        15.0, ge=0.0, le=35.0, description="largest angle off the camera axis at spawn"
    )
    min_elevation_deg: FiniteFloat = Field(
        -5.0,
        ge=-60.0,
        le=60.0,
        description="lowest angle of the intruder above the chaser's horizontal at spawn "
        "(negative: below it, seen against the ground); kept within the camera's "
        "vertical FOV less 5 deg, and the intruder 2 m or more above the ground",
    )
    max_elevation_deg: FiniteFloat = Field(
        5.0, ge=-60.0, le=60.0, description="highest such angle at spawn"
    )

    @model_validator(mode="after")
    def _ranges_ordered(self) -> Self:
        for low, high in (
            ("min_distance_m", "max_distance_m"),
            ("min_altitude_m", "max_altitude_m"),
            ("min_elevation_deg", "max_elevation_deg"),
        ):
            if getattr(self, low) > getattr(self, high):
                raise ValueError(f"{low} must not exceed {high}")
        return self


class OracleNoise(WireModel):
    """Detector-like errors on the oracle's box, so oracle-trained policies transfer.

    Zero by default (the exact oracle). ``chaser detector calibrate`` measures both
    numbers from the shipped detector on held-out frames; ``OracleNoise.detector()``
    in ``sim_server.observation`` loads those measured values.
    """

    edge_jitter: FiniteFloat = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="std of the Gaussian error of each box edge, as a fraction of the "
        "box's width (x edges) or height (y edges)",
    )
    miss_rate: list[tuple[FiniteFloat, FiniteFloat]] = Field(
        default_factory=list,
        max_length=64,
        description="(distance_m, probability) points: a visible intruder goes unseen "
        "with this probability, linear between points, flat beyond them",
    )

    @model_validator(mode="after")
    def _sorted_probabilities(self) -> Self:
        distances = [d for d, _ in self.miss_rate]
        if any(b <= a for a, b in pairwise(distances)):
            raise ValueError("miss_rate: distances must be strictly increasing")
        if any(not 0.0 <= q <= 1.0 for _, q in self.miss_rate):
            raise ValueError("miss_rate: probabilities must lie in [0, 1]")
        return self


class TrackHysteresis(WireModel):
    """Hysteresis in time for detected boxes: a box next to the one taken the frame
    before is taken down to a lower confidence.

    Why: a drone's confidence dips from frame to frame (blur, a darker background, a
    pixel of aliasing) while it stays where it was, and a false alarm seldom appears
    right where the drone just was. So, as Canny's two thresholds do along an edge, a
    frame without a box above the detector's threshold may take a weaker box that
    continues the track; a box above the threshold always wins, wherever it is. The
    lower threshold is a fraction of the detector's, so it suits any weights and any
    threshold a link sets. ``detector_service.track.BoxTrack`` applies it (the sim's
    ``detector`` mode and the MAVLink bridge's detector source). Off is a flag, not a
    null fraction: the clients leave nulls out of their bodies, so a null would arrive
    as the default.
    """

    enabled: bool = Field(
        True, description="false: every frame on its own, the most confident box or none"
    )
    threshold_fraction: FiniteFloat = Field(
        0.5,
        gt=0.0,
        lt=1.0,
        description="a box that continues the track is taken down to this fraction of "
        "the detector's threshold",
    )
    gate: FiniteFloat = Field(
        2.0,
        gt=0.0,
        le=100.0,
        description="a box continues the track when its centre lies within this many of "
        "the previous box's longer sides (at least min_gate_px) of the previous centre",
    )
    min_gate_px: FiniteFloat = Field(
        4.0, ge=0.0, le=10_000.0, description="least gate radius, pixels"
    )
    max_steps: int = Field(
        10,
        ge=1,
        le=10_000,
        description="most frames in a row the track goes on with weak boxes alone; then "
        "it needs a box above the detector's threshold again",
    )


class DetectorLink(WireModel):
    """Where the ``detector`` observation mode sends its frames."""

    url: str = Field(
        "http://127.0.0.1:8200",
        max_length=2048,
        pattern=HTTP_URL_PATTERN,
        description="the detector service's base URL",
    )
    timeout_s: FiniteFloat = Field(5.0, gt=0.0, le=60.0, description="per request")
    threshold: FiniteFloat | None = Field(
        None, gt=0.0, lt=1.0, description="confidence threshold; null: the model's default"
    )
    track: TrackHysteresis = TrackHysteresis()


class EnvConfig(WireModel):
    """Everything that defines one environment; the body of ``POST /v1/envs``."""

    scenario: ScenarioName = Field(
        ScenarioName.ANY, description="intruder behaviour; 'any' draws one per episode"
    )
    seed: int | None = Field(None, ge=0, le=2**63 - 1)
    dt: FiniteFloat = Field(0.1, ge=0.01, le=1.0, description="control step, s")
    physics_hz: int = Field(240, ge=240, le=2400, description="physics substep rate")
    autopilot_hz: int = Field(
        60,
        ge=10,
        le=2400,
        description="rate of the simulated autopilot's loops; motor forces are held "
        "between its updates while physics keeps its own rate",
    )
    max_steps: int = Field(1500, ge=1, le=1_000_000, description="truncation horizon")
    lost_limit: int = Field(50, ge=1, le=100_000, description="T_max, steps out of view")
    observation_mode: Literal["oracle", "detector"] = Field(
        "oracle",
        description="'oracle' projects the intruder's hull into the image (with optional "
        "oracle_noise); 'detector' renders the frame and asks the detector service. The "
        "reward, visibility and the lost limit always use the true (oracle) box",
    )
    oracle_noise: OracleNoise = OracleNoise()
    detector: DetectorLink = DetectorLink()
    history: int = Field(5, ge=1, le=32, description="observations stacked in the state")
    intruder_min_speed_mps: FiniteFloat = Field(5.0, ge=0.5, le=25.0)
    intruder_max_speed_mps: FiniteFloat = Field(10.0, ge=0.5, le=25.0)
    buildings: int = Field(0, ge=0, le=64, description="random box buildings (occluders)")
    scenery: Scenery = Field(
        "plain",
        description="'textured' lays procedural ground and façade textures over the world "
        "(sim_server.textures), drawn per episode from the env's seed; only rendered "
        "frames change, never physics, visibility or the oracle's box",
    )
    wind_mps: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = Field(
        (0.0, 0.0, 0.0), description="steady wind, world frame, m/s"
    )
    waypoints: Waypoints | None = Field(None, description="timed path of the 'custom' scenario")
    camera: CameraConfig = CameraConfig()
    reward: RewardConfig = RewardConfig()
    action: ActionLimits = ActionLimits()
    spawn: SpawnConfig = SpawnConfig()

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if self.physics_hz % self.autopilot_hz:
            raise ValueError("autopilot_hz must divide physics_hz")
        updates = self.dt * self.autopilot_hz
        if abs(updates - round(updates)) > 1e-6:
            raise ValueError(f"dt * autopilot_hz must be a whole number (got {updates:g})")
        if self.intruder_min_speed_mps > self.intruder_max_speed_mps:
            raise ValueError("intruder_min_speed_mps must not exceed intruder_max_speed_mps")
        if self.scenario is ScenarioName.CUSTOM and self.waypoints is None:
            raise ValueError("scenario 'custom' needs waypoints")
        return self

    @property
    def autopilot_updates(self) -> int:
        """Autopilot updates per control step."""
        return round(self.dt * self.autopilot_hz)
