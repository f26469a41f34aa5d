"""Requests and responses of the sim server (``/v1/...``).

Conventions used everywhere in the project:

* Boxes are **normalised image coordinates** in [0, 1]: x to the right over the
  image width, y downwards over the image height. They do not change meaning
  when the camera resolution changes.
* The "not seen" sentinel is the all-zero box with ``visible = false``; a seen
  box always has positive width, so the zeros are unambiguous in a state stack.
* Velocities in observations are in the chaser's **heading frame** (forward,
  left, up; m/s), heading is the yaw in radians in [-pi, pi], counter-clockwise
  from world x (east).
* World frame: x east, y north, z up, metres.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, Field

from shared_schemas.config import (
    EnvConfig,
    FiniteFloat,
    ScenarioName,
    Waypoints,
    WireModel,
)

OBSERVATION_SIZE = 8
ACTION_SIZE = 4

ActionValue = Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False, strict=True)]
"""Strict: ``true`` or ``"0.5"`` is a client bug to report, not a number to guess."""
Action = Annotated[list[ActionValue], Field(min_length=ACTION_SIZE, max_length=ACTION_SIZE)]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]


class Box(WireModel):
    """An axis-aligned box in normalised image coordinates."""

    x_low: float
    y_low: float
    x_high: float
    y_high: float


class Observation(WireModel):
    """Paper §4.2's O_t: the intruder's box and the chaser's velocity and heading."""

    x_low: float
    y_low: float
    x_high: float
    y_high: float
    v_x: float = Field(description="forward speed, heading frame, m/s")
    v_y: float = Field(description="leftward speed, heading frame, m/s")
    v_z: float = Field(description="climb rate, m/s")
    yaw: float = Field(description="heading, rad, [-pi, pi]")
    visible: bool = Field(description="false: the box is the all-zero sentinel")

    def vector(self) -> list[float]:
        """The 8 numbers in the order the state stacks them."""
        return [
            self.x_low,
            self.y_low,
            self.x_high,
            self.y_high,
            self.v_x,
            self.v_y,
            self.v_z,
            self.yaw,
        ]


class RewardTerms(WireModel):
    """The three raw terms (before weighting) and the weighted total."""

    track: float
    align: float
    penalty: float
    total: float


class Pose(WireModel):
    """A drone's state in the world frame."""

    position: Vec3
    velocity: Vec3
    rpy: Vec3 = Field(description="roll, pitch, yaw, rad")


class Setpoint(WireModel):
    """The velocity setpoint the flight controller received this step (after clipping)."""

    forward_mps: float
    lateral_mps: float
    vertical_mps: float
    yaw_rate_dps: float


class StepInfo(WireModel):
    """Ground truth beside the observation, for metrics and debugging."""

    step: int = Field(description="control steps taken in this episode")
    episode: int = Field(description="episodes started in this env, from 1")
    time_s: float = Field(description="simulated time in this episode")
    scenario: ScenarioName = Field(description="intruder behaviour of this episode")
    true_box: Box | None = Field(description="oracle box; null when not visible")
    drone_box: Box | None = Field(
        None,
        description="the box of the intruder's own pixels in the rendered frame, as the "
        "detector's labels are (true_box, the hull's, is up to a pixel wider); detector "
        "mode only, null when not visible",
    )
    observed_box: Box | None = Field(
        None,
        description="the box in the observation: the oracle's (maybe with noise) or the "
        "detector's best; null when not seen",
    )
    detection_confidence: float | None = Field(
        None, description="the detector's confidence in observed_box (detector mode)"
    )
    detector_latency_ms: float | None = Field(
        None, description="round trip to the detector service (detector mode)"
    )
    visible: bool = Field(description="intruder inside the view and not occluded")
    occluded: bool = Field(description="inside the view but hidden by an obstacle")
    steps_lost: int = Field(description="consecutive steps out of view")
    distance_m: float = Field(description="chaser to intruder")
    trajectory_error_m: float = Field(description="chaser to the intruder's path so far")
    too_close: bool
    collided: bool = Field(description="the chaser touched the ground or an obstacle")
    setpoint: Setpoint
    chaser: Pose
    intruder: Pose


class CameraIntrinsics(WireModel):
    """Pinhole intrinsics of the rendered image, in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    hfov_deg: float
    vfov_deg: float


class SpaceSpec(WireModel):
    """A Gymnasium ``Box`` space as data."""

    shape: list[int]
    low: list[float]
    high: list[float]
    dtype: Literal["float32"] = "float32"


class EnvCreated(WireModel):
    """Answer to ``POST /v1/envs``."""

    env_id: str
    config: EnvConfig
    camera: CameraIntrinsics
    observation_space: SpaceSpec
    action_space: SpaceSpec
    protocol_version: str


class EnvSummary(WireModel):
    env_id: str
    scenario: ScenarioName
    episode: int
    step: int
    idle_s: float


class EnvList(WireModel):
    envs: list[EnvSummary]
    max_envs: int


class ResetRequest(WireModel):
    """Body of ``POST /v1/envs/{id}/reset``; every field optional."""

    seed: int | None = Field(None, ge=0, le=2**63 - 1)
    scenario: ScenarioName | None = None
    waypoints: Waypoints | None = None


class ResetResponse(WireModel):
    observation: Observation
    state: list[list[float]] = Field(description="history x 8, oldest first")
    info: StepInfo


class StepRequest(WireModel):
    """Body of ``POST /v1/envs/{id}/step``: the policy's output in [-1, 1]^4."""

    action: Action = Field(description="forward, lateral, vertical, yaw rate in [-1, 1]")


class StepResult(WireModel):
    observation: Observation
    state: list[list[float]] = Field(description="history x 8, oldest first")
    reward: float
    reward_terms: RewardTerms
    terminated: bool = Field(description="episode ended by the task (intruder lost)")
    truncated: bool = Field(description="episode cut by the step limit; bootstrap")
    info: StepInfo


class BatchStepItem(WireModel):
    env_id: str = Field(min_length=1, max_length=64)
    action: Action


class BatchStepRequest(WireModel):
    """Body of ``POST /v1/step``: one action for each of many envs of this server."""

    items: list[BatchStepItem] = Field(min_length=1, max_length=1024)


class BatchStepResult(StepResult):
    env_id: str


class BatchStepResponse(WireModel):
    results: list[BatchStepResult]


class RenderQuery(WireModel):
    """Query string of ``GET /v1/envs/{id}/render``."""

    format: Literal["png", "jpeg"] = "png"
    boxes: bool = Field(
        False, description="draw the true box (green) and the observed box (red) on the frame"
    )


class ServerLimits(WireModel):
    max_envs: int
    env_ttl_s: float
    max_body_bytes: int
    max_batch: int


class ServerInfo(WireModel):
    """Answer to ``GET /v1/info``."""

    service: str
    version: str
    protocol_version: str
    scenarios: list[ScenarioName]
    observation_modes: list[str]
    renderers: list[str]
    limits: ServerLimits
    envs_active: int


class Health(WireModel):
    status: Literal["ok"] = "ok"


class ErrorDetail(WireModel):
    """One field error, as pydantic reports it."""

    loc: list[str | int]
    msg: str
    type: str


class ErrorBody(WireModel):
    """Every 4xx/5xx answer of every service."""

    error: str = Field(description="machine-readable code, e.g. 'env_not_found'")
    message: str
    status: int
    details: list[ErrorDetail] = Field(default_factory=list)


# ---- MAVLink vehicle endpoint (``/v1/envs/{id}/mavlink``) ---------------------------------

PORT_PATTERN = r"(6553[0-5]|655[0-2][0-9]|65[0-4][0-9]{2}|6[0-4][0-9]{3}|[1-5][0-9]{4}|[0-9]{1,4})"
"""0-65535 as a regex, so the OpenAPI document says what the server takes."""
LINK_PATTERN = rf"^(udpout|udpin|tcpin):[A-Za-z0-9.\-]{{1,253}}:{PORT_PATTERN}$"


def check_link(url: str) -> str:
    """A ``udpout`` link sends to its port, so it needs a real one (0 only picks a port
    to listen on). Checked here so the answer is a 422 naming ``url``."""
    scheme, _, port = url.split(":")
    if scheme == "udpout" and int(port) == 0:
        raise ValueError("udpout needs the port of the ground station to send to, not 0")
    return url


LinkUrl = Annotated[str, AfterValidator(check_link)]


class VehicleAttach(WireModel):
    """Body of ``POST /v1/envs/{id}/mavlink``: make this env's chaser a MAVLink vehicle."""

    url: LinkUrl = Field(
        "udpin:127.0.0.1:0",
        pattern=LINK_PATTERN,
        description="the vehicle's end of the link: udpout:HOST:PORT (send to a ground "
        "station there), udpin:HOST:PORT or tcpin:HOST:PORT (listen; port 0 picks a free "
        "one, which the answer's url names); the host must be one the server allows",
    )
    speedup: FiniteFloat = Field(
        1.0,
        ge=0.01,
        le=20.0,
        description="simulated seconds per wall-clock second (at 0.01 a 0.1 s step takes "
        "10 s of wall clock; slower is no vehicle at all)",
    )
    seed: int | None = Field(
        None, ge=0, le=2**63 - 1, description="seed of the episode started if the env has none"
    )


class VehicleStatus(WireModel):
    """What the vehicle endpoint of one env is doing (and the latest chase observation)."""

    env_id: str
    url: str = Field(description="the link as bound (a port 0 replaced by the real port)")
    running: bool = Field(description="false once stopped or failed (see error)")
    error: str | None = None
    time_s: float = Field(description="vehicle clock (MAVLink time_boot_ms / 1000)")
    mode: str = Field(description="ArduCopter mode name, e.g. GUIDED")
    custom_mode: int
    armed: bool
    phase: Literal["landed", "takeoff", "flying", "landing"]
    chase_started: bool = Field(
        description="the intruder waits at its start until the first takeoff completes"
    )
    position_ned: Vec3 = Field(description="m from home (the pad), north-east-down")
    velocity_ned: Vec3
    heading_deg: float = Field(description="clockwise from north")
    peers: int = Field(description="ground stations connected (tcpin) or sent to (udp)")
    step: int = Field(description="env steps flown in this episode")
    observation: Observation | None = Field(
        None, description="the latest chase step's observation; null before the chase"
    )


class VehicleList(WireModel):
    """Answer to ``GET /v1/mavlink``: every vehicle endpoint of this server."""

    vehicles: list[VehicleStatus]
