"""The detector's graphs on ONNX Runtime: when they run there, and that they give
PyTorch's boxes on real rendered frames, from any thread."""

from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from detector_service import onnx_graphs
from detector_service.model import Detection, Detector, load_weights
from detector_service.onnx_graphs import OnnxGraph, RuntimeUnavailable, resolve_runtime
from detector_service.service import DetectorService
from detector_service.settings import DEFAULT_WEIGHTS, DetectorServerSettings
from shared_schemas.config import EnvConfig
from sim_server.env import ChaseEnv


def _rendered(width: int, height: int, seed: int) -> np.ndarray:
    """A sim frame with the intruder in view: the env's first frame after a seeded reset."""
    config = EnvConfig.model_validate(
        {"camera": {"width": width, "height": height}, "seed": seed, "scenario": "straight"}
    )
    env = ChaseEnv(config)
    try:
        env.reset()
        return env.frame()
    finally:
        env.close()


def _assert_same(mine: list[Detection], theirs: list[Detection]) -> None:
    assert len(mine) == len(theirs)
    for a, b in zip(mine, theirs, strict=True):
        assert a.box() == pytest.approx(b.box(), abs=1e-3)
        assert a.confidence == pytest.approx(b.confidence, abs=1e-4)


def test_auto_takes_onnxruntime_for_compiled_float32_only(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    assert resolve_runtime("auto", "fp32", compiled=True) == "onnxruntime"
    assert resolve_runtime("auto", "bf16", compiled=True) == "torch"  # no bf16 kernels
    assert resolve_runtime("auto", "fp32", compiled=False) == "torch"  # the eager path
    assert resolve_runtime("torch", "fp32", compiled=True) == "torch"
    assert resolve_runtime("onnxruntime", "fp32", compiled=True) == "onnxruntime"
    with pytest.raises(RuntimeUnavailable, match="float32 only"):
        resolve_runtime("onnxruntime", "bf16", compiled=True)
    with pytest.raises(RuntimeUnavailable, match="compiled=False"):
        resolve_runtime("onnxruntime", "fp32", compiled=False)
    monkeypatch.setattr(onnx_graphs, "onnxruntime_installed", lambda: False)
    assert resolve_runtime("auto", "fp32", compiled=True) == "torch"  # a torch-only install
    with pytest.raises(RuntimeUnavailable, match="not installed"):
        resolve_runtime("onnxruntime", "fp32", compiled=True)


def test_both_runtimes_find_the_rendered_drone_alike() -> None:
    model = load_weights(DEFAULT_WEIGHTS)
    torch_graphs = Detector(model, precision="fp32", runtime="torch")
    onnx = Detector(model, precision="fp32", runtime="onnxruntime")
    assert (torch_graphs.runtime, onnx.runtime) == ("torch", "onnxruntime")
    for width, height, seed in ((160, 120, 3), (320, 240, 5)):
        frame = _rendered(width, height, seed)
        mine = onnx.detect(frame)
        assert mine, f"no drone found at {width}x{height}"  # a box to compare
        _assert_same(mine, torch_graphs.detect(frame))
        # every peak the crop stage looks at, and a batch of three
        low = onnx.detect_batch([frame] * 3, threshold=0.01)
        for boxes in low:
            _assert_same(boxes, torch_graphs.detect(frame, threshold=0.01))
    assert all(isinstance(g, OnnxGraph) for g in onnx.graphs.values())
    assert isinstance(onnx.crop_graph, OnnxGraph)
    assert not any(isinstance(g, OnnxGraph) for g in torch_graphs.graphs.values())


def test_a_graph_takes_the_thread_count_torch_has_when_it_is_made() -> None:
    model = load_weights(DEFAULT_WEIGHTS)
    frame = np.random.default_rng(2).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    previous = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            detector = Detector(model, precision="fp32", runtime="onnxruntime")
            detector.detect(frame, threshold=0.01)
            graph = detector.graphs[(120, 160)]
            assert isinstance(graph, OnnxGraph)
            assert graph.session.get_session_options().intra_op_num_threads == threads
    finally:
        torch.set_num_threads(previous)


def test_threads_sharing_one_detector_get_each_their_own_answer() -> None:
    detector = Detector(load_weights(DEFAULT_WEIGHTS), precision="fp32", runtime="onnxruntime")
    rng = np.random.default_rng(9)
    frames = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(4)]
    frames.append(_rendered(160, 120, 3))
    alone = [detector.detect(f, threshold=0.01) for f in frames]
    with ThreadPoolExecutor(max_workers=4) as pool:
        shared = list(pool.map(lambda f: detector.detect(f, threshold=0.01), frames * 6))
    for k, boxes in enumerate(shared):
        _assert_same(boxes, alone[k % len(frames)])


def test_the_service_says_its_runtime_and_refuses_one_that_cannot_run(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    path = Path(DEFAULT_WEIGHTS)
    info = DetectorService.from_file(path, precision="fp32").model_info
    assert info.runtime == "onnxruntime"  # auto, in float32
    info = DetectorService.from_file(path, precision="fp32", runtime="torch").model_info
    assert info.runtime == "torch"
    monkeypatch.setenv("CHASER_DETECTOR_RUNTIME", "torch")
    assert DetectorServerSettings.from_env({}).runtime == "torch"
    monkeypatch.setenv("CHASER_DETECTOR_RUNTIME", "tensorrt")
    with pytest.raises(ValidationError, match="runtime"):
        DetectorServerSettings.from_env({})
    monkeypatch.delenv("CHASER_DETECTOR_RUNTIME")
    serve = [sys.executable, "-m", "chaser.cli", "detector", "serve"]
    done = subprocess.run(
        [*serve, "--runtime", "onnxruntime", "--precision", "bf16"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2
    assert "runtime onnxruntime runs float32 only" in done.stderr
