"""The detector's two inference graphs exported to ONNX and run by ONNX Runtime.

Why a second runtime: in float32 on one core, ONNX Runtime's convolutions beat
PyTorch's on this network's small maps. PyTorch sends a 3x3 convolution at batch 1 to
oneDNN only when its input holds more than 20 480 values, and the rest (10 of the first
stage's 14 convolutions, 5 of the crop stage's 7) to its slow im2col path, which took
half the graph's time in a profile. Side by side on an AVX2-only AMD EPYC, one
thread, the frozen TorchScript graphs against these (docs/detector.md, "Detector latency"):
the first stage 1.14 against 1.82 ms on a 160x120 frame, the crop stage 0.45
against 0.80 ms a window, with the same outputs to 1e-5 px. In bfloat16 the
TorchScript graphs stay (``resolve_runtime``): ONNX Runtime's CPU kernels are float32.

The graphs are exported from the weights file when a ``Detector`` first needs them,
as the TorchScript graphs are traced, so there is one weights file and nothing to keep
in step with it: about 0.1-1 s a graph, once.
"""

from __future__ import annotations

import importlib.util
import io
import threading
import warnings
from typing import Any

import numpy as np
import torch
from torch import nn

from shared_schemas.detector import Precision, RequestedRuntime, Runtime

OPSET = 17
"""The ONNX operator set the graphs are exported at (ONNX Runtime 1.14 and later)."""


_EXPORTING = threading.Lock()
"""``torch.onnx.export`` keeps its state in module globals: one export at a time in a
process (four threads exporting at once failed ``GLOBALS.in_onnx_export``)."""


class RuntimeUnavailable(Exception):
    """A runtime asked for by name that cannot run here, or cannot run ``precision``."""


def onnxruntime_installed() -> bool:
    """Whether ``onnxruntime`` (and ``onnx``, which the exporter writes with) import here."""
    return all(importlib.util.find_spec(name) is not None for name in ("onnxruntime", "onnx"))


def resolve_runtime(requested: RequestedRuntime, precision: Precision, compiled: bool) -> Runtime:
    """``auto`` made definite: ONNX Runtime for compiled float32 graphs where it is
    installed; PyTorch for bfloat16 and for the eager path (``compiled=False``).

    Why not ONNX Runtime in bfloat16 too: its CPU convolutions have no bfloat16
    kernels, and PyTorch's bfloat16 graphs were measured faster than its float32 ones
    on a CPU with native bfloat16 (0.58-0.79x); ONNX Runtime was not measured there.
    """
    if requested == "torch":
        return "torch"
    problem = None
    if precision == "bf16":
        problem = "runs float32 only, and the precision resolved to bf16 (ask for fp32)"
    elif not compiled:
        problem = "runs only the compiled graphs (compiled=False runs PyTorch eagerly)"
    elif not onnxruntime_installed():
        problem = "is not installed here (pip install onnxruntime onnx)"
    if problem is None:
        return "onnxruntime"
    if requested == "auto":
        return "torch"
    raise RuntimeUnavailable(f"runtime onnxruntime {problem}")


class OnnxGraph:
    """One exported graph in an ONNX Runtime session, called as the TorchScript graph it
    stands in for is called: torch tensors in, a tuple of torch tensors out.

    ``InferenceSession.run`` may be called from several threads at once, as the
    service's threads share one ``Detector``. A graph of one output returns that
    tensor, as a traced module does.
    """

    def __init__(self, model: bytes, input_names: tuple[str, ...], threads: int) -> None:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3  # errors only: not a line per session on stderr
        self.session = onnxruntime.InferenceSession(
            model, options, providers=["CPUExecutionProvider"]
        )
        self.input_names = input_names

    def __call__(self, *inputs: torch.Tensor) -> Any:
        # A frame batch arrives as an NCHW view of NHWC memory; the graph takes NCHW.
        feeds = {
            name: np.ascontiguousarray(tensor.numpy())
            for name, tensor in zip(self.input_names, inputs, strict=True)
        }
        outputs = tuple(torch.from_numpy(out) for out in self.session.run(None, feeds))
        return outputs[0] if len(outputs) == 1 else outputs


def export_graph(
    module: nn.Module,
    example: tuple[torch.Tensor, ...],
    input_names: tuple[str, ...],
    output_names: tuple[str, ...],
) -> OnnxGraph:
    """``module`` traced on ``example`` into ONNX, any batch size along the first axis,
    in a session with this process's torch thread count.

    Only the first axis is dynamic: the graph's inputs keep ``example``'s other sides,
    so a first-stage graph serves only frames of that size, as a traced one does
    (``model.compile_for_inference``). The exporter is the TorchScript-based one
    (``dynamo=False``), deprecated as TorchScript is; its successor needs
    ``onnxscript``, and the pinned torch keeps this one.
    """
    buffer = io.BytesIO()
    with _EXPORTING, warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # the size checks, fixed
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter
        torch.onnx.export(
            module.eval(),
            example,
            buffer,  # type: ignore[arg-type]  # the TorchScript exporter takes a file object
            dynamo=False,
            input_names=list(input_names),
            output_names=list(output_names),
            dynamic_axes={name: {0: "n"} for name in (*input_names, *output_names)},
            opset_version=OPSET,
        )
    return OnnxGraph(buffer.getvalue(), input_names, torch.get_num_threads())
