"""The detector's graphs on ONNX Runtime: when they run there, and that they give
PyTorch's boxes on real rendered frames, from any thread."""

from __future__ import annotations

import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from detector_service import onnx_graphs
from detector_service.model import Detection, Detector, fold_batchnorm, load_weights
from detector_service.onnx_graphs import (
    OnnxGraph,
    RuntimeUnavailable,
    export_graph,
    resolve_runtime,
)
from detector_service.service import DetectorService
from detector_service.settings import DEFAULT_WEIGHTS, DetectorServerSettings
from sim_server.env import first_frame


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
        frame = first_frame(width, height, seed)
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
    """The service's threads share one ``Detector`` from its first request on: the
    graphs they need are made once, one export at a time (``torch.onnx.export`` keeps
    its state in globals, and four threads exporting at once failed)."""
    model = load_weights(DEFAULT_WEIGHTS)
    shared = Detector(model, precision="fp32", runtime="onnxruntime")
    rng = np.random.default_rng(9)
    sizes = ((120, 160), (240, 320), (100, 150))
    frames = [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in (0, 1) for size in sizes]
    frames.insert(3, first_frame(160, 120, 3))  # the first four: three sizes and a drone
    start = threading.Barrier(4)

    def first_use(frame: np.ndarray) -> list[Detection]:
        start.wait(timeout=60)  # the four set off together
        return shared.detect(frame, threshold=0.01)

    with ThreadPoolExecutor(max_workers=4) as pool:
        answers = list(pool.map(first_use, frames[:4]))
        answers += pool.map(lambda f: shared.detect(f, threshold=0.01), frames[4:] * 4)
    order = frames[:4] + frames[4:] * 4
    alone = Detector(model, precision="fp32", runtime="onnxruntime")
    for frame, boxes in zip(order, answers, strict=True):
        _assert_same(boxes, alone.detect(frame, threshold=0.01))
    assert sorted(shared.graphs) == sorted(sizes)
    assert all(isinstance(g, OnnxGraph) for g in shared.graphs.values())


@pytest.mark.parametrize(("height", "width"), [(1, 1), (2, 3), (5, 7), (100, 150), (121, 161)])
def test_an_exported_first_stage_crops_its_output_as_the_model_does(
    height: int, width: int
) -> None:
    """The model crops its output to the frame's ceil(H/4) x ceil(W/4) cells; an
    exported graph's integer division truncates, so a ceiling written as a floor of
    negatives cropped a cell short (none at all under 4 px, where ONNX Runtime then
    failed on the empty map)."""
    model = fold_batchnorm(load_weights(DEFAULT_WEIGHTS))
    frames = torch.from_numpy(
        np.random.default_rng(height).integers(0, 256, (2, height, width, 3), dtype=np.uint8)
    ).permute(0, 3, 1, 2)
    graph = export_graph(model, (frames,), ("images",), ("outputs",))
    with torch.inference_mode():
        expected = model(frames)
    got = graph(frames)
    stride = model.config.stride
    assert tuple(got.shape) == tuple(expected.shape)
    assert tuple(got.shape[2:]) == (-(-height // stride), -(-width // stride))
    assert torch.allclose(got, expected, atol=1e-4)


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


def test_warming_up_makes_both_graphs_before_the_first_frame() -> None:
    model = load_weights(DEFAULT_WEIGHTS)
    detector = Detector(model, precision="fp32", runtime="onnxruntime")
    detector.warm_up(160, 120)
    assert list(detector.graphs) == [(120, 160)]
    assert isinstance(detector.crop_graph, OnnxGraph)
    frame = first_frame(160, 120, 3)
    reference = Detector(model, precision="fp32", runtime="torch")
    _assert_same(detector.detect(frame), reference.detect(frame))
