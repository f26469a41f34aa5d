"""The sim server's live view (``/view``) loaded in real headless Chromium.

A real sim server with a token, two envs that step in a background thread while the
page is open; Chromium (Debian's ``chromium``, installed by ``.ci/run``) loads the
page with the token in the address's fragment, runs its script for a few seconds of
virtual time and prints the DOM, or takes a screenshot. The page marks what it did
in ``data-`` attributes: frames decoded (with their size) and distinct steps shown.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared_schemas.auth import TOKEN_ENV
from shared_schemas.config import EnvConfig
from sim_server.imaging import TRUE_BOX_BGR
from trainer_client.local_server import LocalSimServer
from trainer_client.sim_client import SimClient

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
TOKEN = "view-token-1"
CAMERA = {"width": 160, "height": 120}
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Chromium is not installed (Debian package chromium; .ci/run)"
)


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, list[str]]]:
    log = tmp_path_factory.mktemp("view") / "sim.log"
    with LocalSimServer(log_path=log, env={TOKEN_ENV: TOKEN}) as url:
        with SimClient(url, timeout_s=20, token=TOKEN) as client:
            # A straight flight with the intruder well in view, that never ends.
            config = {"camera": CAMERA, "scenario": "straight", "lost_limit": 100_000}
            ids = [client.create_env(EnvConfig.model_validate(config)).env_id for _ in range(2)]
            for env_id in ids:
                client.reset(env_id, seed=7)
                client.step(env_id, [0.0, 0.0, 0.0, 0.0])
        yield url, ids


def chromium(url: str, profile: Path, *extra: str, budget_ms: int = 4000) -> str:
    assert CHROMIUM is not None
    options = [f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}", *extra]
    run = subprocess.run(
        [CHROMIUM, *FLAGS, *options, url],
        capture_output=True,
        text=True,
        timeout=90,
        check=False,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


class Stepper:
    """Steps the envs (as a trainer would) until stopped: the page must see them move."""

    def __init__(self, url: str, ids: list[str]) -> None:
        self.url, self.ids = url, ids
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with SimClient(self.url, timeout_s=20, token=TOKEN) as client:
            for _ in range(2000):  # bounded: ~20 s at most, stopped long before
                if self.stop.wait(0.01):
                    return
                client.step_batch({i: [0.05, 0.0, 0.0, 0.0] for i in self.ids})

    def __enter__(self) -> Stepper:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=30)


def cards(dom: str) -> dict[str, dict[str, str]]:
    found = {}
    for match in re.finditer(r'<div class="env" ([^>]*)>', dom):
        attrs = dict(re.findall(r'data-([a-z]+)="([^"]*)"', match.group(1)))
        found[attrs["env"]] = attrs
    return found


def test_the_page_shows_every_env_live_with_its_reward_terms(
    sim: tuple[str, list[str]], tmp_path: Path
) -> None:
    url, ids = sim
    with Stepper(url, ids):
        dom = chromium(f"{url}/view#token={TOKEN}&interval=150", tmp_path / "p", "--dump-dom")
    shown = cards(dom)
    assert set(shown) == set(ids), dom[-3000:]
    for env_id, attrs in shown.items():
        assert int(attrs["frames"]) >= 2, f"{env_id}: frames did not refresh"
        assert (attrs["width"], attrs["height"]) == ("160", "120"), "a decoded camera frame"
        assert int(attrs["updates"]) >= 2, f"{env_id}: the page never showed a newer step"
    assert re.search(r'<img alt="camera of env \w+" src="blob:', dom)
    for term in ("track (R_track)", "align (R_align)", "penalty (R_penalty)"):
        assert re.search(re.escape(term) + r"</td><td>-?\d+\.\d\d</td>", dom), term
    assert 'id="login" hidden' in dom, "the token was accepted"


def test_without_the_token_the_page_asks_for_it(sim: tuple[str, list[str]], tmp_path: Path) -> None:
    url, _ = sim
    dom = chromium(f"{url}/view", tmp_path / "p", "--dump-dom", budget_ms=2000)
    assert "401: this server needs its token" in dom
    assert '<form id="login">' in dom, "the form is shown"
    assert not cards(dom), "nothing is shown without the token"


def test_a_screenshot_shows_the_frame_with_its_true_box(
    sim: tuple[str, list[str]], tmp_path: Path
) -> None:
    url, _ = sim
    shot = tmp_path / "view.png"
    chromium(
        f"{url}/view#token={TOKEN}&format=png",
        tmp_path / "p",
        f"--screenshot={shot}",
        "--window-size=900,700",
        budget_ms=3000,
    )
    image = cv2.imread(str(shot))
    assert image is not None, "no screenshot"
    # The true box is drawn green (TRUE_BOX_BGR) into the frame; pixelated scaling keeps it.
    # Below the header only: its legend is written in a green too.
    frames = image[110:].astype(int)
    green = np.all(np.abs(frames - np.array(TRUE_BOX_BGR)) <= 12, axis=2)
    assert green.sum() >= 8, "no true box on screen: no frame appeared"
