"""The sim's ``detector`` observation mode against a real detector service on loopback.

Plumbing, outage and recovery use a freshly initialised model (its boxes are noise;
what matters is that frames go out and answers come back). How well the shipped
weights see the intruder through this same path is in ``test_detector_quality.py``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from detector_service.local_server import LocalDetectorServer
from shared_schemas.config import EnvConfig, TrackHysteresis
from sim_server.env import ChaseEnv
from sim_server.errors import DetectorUnavailable
from trainer_client.local_server import LocalSimServer, free_port
from trainer_client.sim_client import SimClient, SimClientError

CAMERA = {"width": 160, "height": 120}


@pytest.fixture(scope="module")
def weights(fresh_weights: Path) -> Path:
    return fresh_weights


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalSimServer]:
    server = LocalSimServer(log_path=tmp_path_factory.mktemp("sim") / "sim.log")
    try:
        server.start()
        yield server
    finally:
        server.stop()


def detector_config(url: str, threshold: float | None = None) -> EnvConfig:
    return EnvConfig.model_validate(
        {
            "camera": CAMERA,
            "seed": 4,
            "scenario": "straight",
            "observation_mode": "detector",
            "detector": {"url": url, "timeout_s": 5.0, "threshold": threshold},
        }
    )


def test_frames_go_to_the_detector_and_both_boxes_come_back(weights: Path, tmp_path: Path) -> None:
    with LocalDetectorServer(weights, log_path=tmp_path / "det.log") as url:
        # An untrained head scores every cell near its 0.01 prior: 0.005 gives boxes.
        env = ChaseEnv(detector_config(url, threshold=0.005))
        state, info = env.reset()
        hull, drone = info["true_box_px"], info["drone_box_px"]
        assert hull is not None and drone is not None
        # The drone's own pixels lie within its projected hull (a pixel of slack each side),
        # and the drawn box is never the wider one: that is why the labels are the pixels.
        assert drone[0] >= hull[0] - 1 and drone[1] >= hull[1] - 1
        assert drone[2] <= hull[2] + 1 and drone[3] <= hull[3] + 1
        assert (drone[2] - drone[0]) * (drone[3] - drone[1]) <= (hull[2] - hull[0]) * (
            hull[3] - hull[1]
        )
        seen = info["observed_box_px"]
        assert seen is not None and info["detection_confidence"] is not None
        w, h = CAMERA["width"], CAMERA["height"]
        assert state[-1, :4].tolist() == pytest.approx(
            [seen[0] / w, seen[1] / h, seen[2] / w, seen[3] / h], abs=1e-6
        )
        _, reward, *_ = env.step([0.0, 0.0, 0.0, 0.0])
        env.close()
        # The same flight under the exact oracle scores the same reward: the reward
        # judges the true box, not the (here meaningless) detection.
        oracle = ChaseEnv(detector_config(url).model_copy(update={"observation_mode": "oracle"}))
        _, oracle_info = oracle.reset()
        assert oracle_info["drone_box_px"] is None  # no frame is rendered to find it in
        _, oracle_reward, *_ = oracle.step([0.0, 0.0, 0.0, 0.0])
        oracle.close()
        assert reward == oracle_reward


def test_outage_is_a_503_naming_the_detector_and_recovery_follows(
    weights: Path, sim: LocalSimServer, tmp_path: Path
) -> None:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with SimClient(sim.url, timeout_s=20.0) as client:
        env_id = client.create_env(detector_config(url)).env_id
        with pytest.raises(SimClientError) as refused:
            client.reset(env_id, seed=1)
        assert refused.value.status == 503
        body = refused.value.body
        assert body is not None and body.error == "detector_unavailable"
        assert url in body.message
        with LocalDetectorServer(weights, log_path=tmp_path / "det.log", port=port):
            result = client.reset(env_id, seed=1)
            assert result.info.true_box is not None
            assert result.info.drone_box is not None  # on the wire too
            step = client.step(env_id, [0.0, 0.0, 0.0, 0.0])
            assert step.info.detector_latency_ms is not None
            assert step.info.detector_latency_ms > 0.0
        # The detector is gone again mid-episode: the step says so and ends the episode.
        with pytest.raises(SimClientError) as lost:
            client.step(env_id, [0.0, 0.0, 0.0, 0.0])
        assert lost.value.status == 503 and url in str(lost.value.body)
        with pytest.raises(SimClientError) as over:
            client.step(env_id, [0.0, 0.0, 0.0, 0.0])
        assert over.value.status == 409  # reset it once the detector is back
        assert client.health().status == "ok"


def test_in_process_env_raises_the_typed_error() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    env = ChaseEnv(detector_config(url))
    with pytest.raises(DetectorUnavailable, match=url):
        env.reset()
    assert env.needs_reset
    env.close()


def test_the_track_settings_reach_the_servers_env(sim: LocalSimServer) -> None:
    """The clients leave nulls out of their bodies: every setting of the track, off
    included, must arrive as sent (an off that was a null fraction arrived as on)."""
    url = f"http://127.0.0.1:{free_port()}"
    track = {"enabled": False, "threshold_fraction": 0.3, "gate": 1.5, "max_steps": 4}
    config = detector_config(url).model_copy(deep=True)
    config.detector.track = TrackHysteresis.model_validate(track)
    with SimClient(sim.url) as client:
        created = client.create_env(config)
        assert created.config.detector.track.model_dump(include=set(track)) == track
        client.delete_env(created.env_id)
