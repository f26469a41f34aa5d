"""The sim server's live view: what ``GET /v1/view`` answers for the ``/view`` page."""

from __future__ import annotations

from pydantic import Field

from shared_schemas.config import ScenarioName, WireModel
from shared_schemas.sim import Box, RewardTerms


class ViewEnv(WireModel):
    """One env as the page shows it: its latest step (or reset) and its camera size."""

    env_id: str
    scenario: ScenarioName
    observation_mode: str
    width: int = Field(description="camera width, px")
    height: int = Field(description="camera height, px")
    episode: int
    step: int
    reward: float | None = Field(description="the latest step's reward; null after a reset")
    reward_terms: RewardTerms | None
    true_box: Box | None = Field(description="oracle box, normalised; null when not visible")
    observed_box: Box | None = Field(description="the box the policy saw (detector/oracle)")
    detection_confidence: float | None
    visible: bool
    distance_m: float


class ViewSnapshot(WireModel):
    """Every env of the server that has started an episode."""

    envs: list[ViewEnv]
