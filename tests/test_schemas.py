"""The wire models refuse what the env could not honour."""

from __future__ import annotations

import re

import pytest
from pydantic import ValidationError

from shared_schemas.config import DetectorLink, EnvConfig, ScenarioName
from shared_schemas.openapi import SIM_ROUTES, build_openapi
from shared_schemas.sim import StepRequest


def test_defaults_are_the_papers_setting() -> None:
    c = EnvConfig()
    assert (c.reward.alpha_track, c.reward.beta_align, c.reward.gamma_penalty) == (0.4, 0.4, 0.2)
    assert (c.reward.align_best, c.reward.align_worst, c.reward.align_range_px) == (10, -150, 200)
    assert (c.reward.track_worst, c.reward.track_best, c.reward.track_range_px) == (-100, 5, 200)
    assert (c.reward.too_close_penalty, c.reward.lost_penalty) == (-50, -250)
    assert (c.lost_limit, c.max_steps, c.dt, c.history) == (50, 1500, 0.1, 5)
    assert c.action.max_setpoint_change_mps == 2.0
    assert c.action.max_forward_mps > 10.0, "the chaser must out-fly a 10 m/s intruder"
    assert c.physics_hz >= 240


@pytest.mark.parametrize(
    "bad",
    [
        {"dt": 0.013},
        {"autopilot_hz": 70},
        {"physics_hz": 100},
        {"scenario": "custom"},
        {"scenario": "nope"},
        {"bogus": 1},
        {"camera": {"width": 8}},
        {"intruder_min_speed_mps": 9, "intruder_max_speed_mps": 5},
        {"spawn": {"min_distance_m": 30, "max_distance_m": 10}},
        {"scenario": "custom", "waypoints": [{"t": 0, "x": 0, "y": 0, "z": 10}]},
        {
            "scenario": "custom",
            "waypoints": [{"t": 1, "x": 0, "y": 0, "z": 10}, {"t": 1, "x": 5, "y": 0, "z": 10}],
        },
    ],
)
def test_invalid_configs_are_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        EnvConfig.model_validate(bad)


@pytest.mark.parametrize(
    "payload",
    [
        b'{"action": [NaN, 0, 0, 0]}',
        b'{"action": [Infinity, 0, 0, 0]}',
        b'{"action": [0, 0, 0]}',
        b'{"action": [0, 0, 0, 0, 0]}',
        b'{"action": [1.5, 0, 0, 0]}',
        b'{"action": ["a", 0, 0, 0]}',
        b'{"action": [0, 0, 0, 0], "extra": 1}',
        b'{"action": [true, 0, 0, 0]}',
        b'{"action": ["0.5", 0, 0, 0]}',
    ],
)
def test_bad_actions_are_refused(payload: bytes) -> None:
    with pytest.raises(ValidationError):
        StepRequest.model_validate_json(payload)


def test_config_round_trips_through_json() -> None:
    config = EnvConfig(scenario=ScenarioName.ZIGZAG, seed=4, buildings=3)
    assert EnvConfig.model_validate_json(config.model_dump_json()) == config


def test_openapi_document_references_only_defined_schemas() -> None:
    doc = build_openapi("t", "0", SIM_ROUTES)
    defined = set(doc["components"]["schemas"])
    text = str(doc)
    refs = {part.split("'")[0] for part in text.split("#/components/schemas/")[1:]}
    assert refs <= defined
    assert {"EnvConfig", "StepResult", "ErrorBody", "BatchStepRequest"} <= defined


URLS = [
    "http://127.0.0.1:8200",
    "https://detector.lan:8443/api/",
    "http://[::1]:8200",
    "http://h/path?q=1&r=%20",
    "http://",
    "ftp://host",
    "http://a b",
    "http://a/b c",
    "http://a\tb",
    "http://\x85",
    "http://\xa0",
    "http://a/\u2028",
    "http://a/\r",
    "http://é.lan",
]


@pytest.mark.parametrize("url", URLS, ids=[ascii(u) for u in URLS])
def test_the_document_and_the_model_agree_on_a_detector_url(url: str) -> None:
    """The OpenAPI document's pattern, read by Python's ``re`` (as the schema property
    tests' strategies read it), and the model (pydantic's Rust regex) give one verdict:
    they once disagreed on U+0085, which a property test found on CI."""
    schema = build_openapi("t", "0", SIM_ROUTES)["components"]["schemas"]["DetectorLink"]
    documented = re.search(schema["properties"]["url"]["pattern"], url) is not None
    try:
        DetectorLink(url=url)
        accepted = True
    except ValidationError:
        accepted = False
    assert documented == accepted
    assert accepted == (url in URLS[:4])
