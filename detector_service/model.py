"""A compact single-class drone detector: a small CNN with a CenterNet-style head.

Why this shape: the intruder is one small object (a few to ~50 px), so anchors and
multi-class machinery buy nothing. A fully-convolutional backbone down to stride 16
(for context) merged back to a stride-4 map predicts, per output cell,

* channel 0: the logit of "a box centre is in this cell" (a heatmap),
* channels 1-2: ``log(w), log(h)`` of the box in input pixels,
* channels 3-4: the sub-cell offset of the centre, in cells (0..1 when trained).

Decoding keeps the cells that are local maxima of the heatmap (a 3x3 max-pool is the
whole NMS) above a threshold. Weights may add a second stage, ``CropNet``, that scores
and boxes each of the best peaks again through a window of the frame
(``detector_service.crops``). Any input size works: the model pads to a multiple of
16 on the right and bottom and crops its output back to ``ceil(H/4) x ceil(W/4)``.
Input is RGB, uint8 values (0..255), NCHW; normalisation happens inside the model so
callers never have to know it.
"""

from __future__ import annotations

import copy
import math
import os
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, PositiveInt, ValidationError, model_validator
from torch import nn

from detector_service.cpu import RequestedPrecision, resolve_precision
from detector_service.crops import (
    CropStageConfig,
    boxes_from_window,
    crop_windows,
    log_scales,
    peak_windows_geometry,
)
from detector_service.onnx_graphs import OnnxGraph, export_graph, resolve_runtime
from detector_service.refine import box_from_logits, crop_window, window_origin
from shared_schemas.detector import Precision, RequestedRuntime, Runtime

WEIGHTS_FORMAT = "chaser-detector/1"
PAD_MULTIPLE = 16
"""The backbone's deepest stride: inputs are padded to a multiple of it."""
PRIOR = 0.01
"""Initial heatmap probability (the focal-loss paper's prior): stable early training."""
COMPILED_SIZES = 8
"""Frame sizes a ``Detector`` compiles a graph for; frames of further sizes run eagerly,
so a caller sending many sizes costs no more than one compile (~0.15 s) per size here."""


class DetectorError(Exception):
    """Base of the detector's errors."""


class WeightsError(DetectorError):
    """A weights file that is missing, unreadable or of another format."""


class ImageError(DetectorError):
    """An image the detector cannot take (wrong shape or dtype)."""


class DetectorConfig(BaseModel):
    """The architecture and the decoding defaults; saved inside every weights file."""

    model_config = ConfigDict(extra="forbid")

    channels: tuple[PositiveInt, PositiveInt, PositiveInt, PositiveInt] = Field(
        (8, 16, 48, 96),
        description="widths at strides 2, 4, 8 and 16: thin where the maps are large "
        "(that is where the time goes), wide where they are small",
    )
    head_channels: int = Field(32, ge=8, description="width of the head")
    stride: Literal[2, 4] = Field(
        4,
        description="output stride: 4, or 2 with the stride-2 features merged in too, so "
        "a box of a few pixels is placed from maps of twice the resolution",
    )
    train_size: tuple[int, int] = Field(
        (320, 240), description="(width, height) the model is trained and benchmarked at"
    )
    threshold: float = Field(0.3, gt=0.0, lt=1.0, description="default confidence threshold")
    top_k: int = Field(10, ge=1, description="most detections decoded per image")
    refine_channels: int = Field(
        0,
        ge=0,
        description="width of the full-resolution edge head that snaps small boxes to "
        "whole pixels (see detector_service.refine); 0: no edge head",
    )
    refine_window: int = Field(32, ge=8, description="side of the edge head's window, px")
    refine_max_size: float = Field(
        20.0,
        gt=0.0,
        description="boxes whose longer side is at most this many pixels are refined; "
        "at larger sizes a pixel is a small part of the IoU",
    )
    crop_stage: CropStageConfig | None = Field(
        None,
        description="the second stage that looks again at each peak through a window of "
        "the frame (see detector_service.crops); None: one stage",
    )

    @model_validator(mode="after")
    def _one_box_refiner(self) -> DetectorConfig:
        if self.crop_stage is not None and self.refine_channels:
            raise ValueError("a model has the edge head or the crop stage, not both")
        return self


@dataclass(frozen=True, slots=True)
class Detection:
    """One box in input-image pixels, with its heatmap confidence."""

    x_low: float
    y_low: float
    x_high: float
    y_high: float
    confidence: float

    def box(self) -> tuple[float, float, float, float]:
        return (self.x_low, self.y_low, self.x_high, self.y_high)


@dataclass(frozen=True, slots=True)
class Features:
    """What one forward pass leaves for the edge head, besides the outputs."""

    outputs: torch.Tensor
    """``(N, 5, ceil(H/s), ceil(W/s))`` at the output stride s: heatmap logit, log
    size, offset."""
    pixels: torch.Tensor
    """The normalised input (-1..1)."""
    stride2: torch.Tensor
    """The stride-2 features."""
    head: torch.Tensor
    """The head's features, at the output stride."""


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class EdgeHead(nn.Module):
    """Per-pixel "the drone covers this pixel" logits over a window (see refine.py).

    It reads the window's pixels, the stride-2 features and the head's stride-4
    features, both upsampled to full resolution. Cheaper variants scored lower on the
    test split, no better than no edge head: the head's features narrowed to 8
    channels by a 1x1 conv before upsampling (80.2 %, against 81.4 %), and their 1x1
    conv added to the first layer at stride 4 (80.0 %, 24 px windows).
    """

    def __init__(self, c2: int, head: int, width: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(_conv(3 + c2 + head, width), _conv(width, width))
        self.logit = nn.Conv2d(width, 1, 1)
        assert self.logit.bias is not None
        nn.init.constant_(self.logit.bias, -2.0)  # most pixels of a window are background

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        """``(K, 3 + c2 + head, win, win)`` → ``(K, win, win)`` logits."""
        out: torch.Tensor = self.logit(self.layers(windows))[:, 0]
        return out


class CropNet(nn.Module):
    """The crop stage: for each window, the logit of "a drone is centred here" and its
    box (window pixels from the window's centre; ``detector_service.crops``).

    Full resolution first, where a drone of a few pixels has its edges, then two or
    three stride-2 steps (``downsamples``) and a fully connected layer: a box is a
    position, so the map is flattened rather than pooled. The window's scale (its log)
    goes in beside it, since the same window pixels mean a different blur and noise per
    scale.
    """

    def __init__(self, config: CropStageConfig) -> None:
        super().__init__()
        w, win = config.width, config.window
        layers = [
            _conv(3, w), _conv(w, w), _conv(w, 2 * w, 2), _conv(2 * w, 2 * w),
            _conv(2 * w, 64, 2), _conv(64, 64),
        ]  # fmt: skip
        layers += [_conv(64, 64, 2) for _ in range(config.downsamples - 2)]
        self.body = nn.Sequential(*layers)
        grid = win // 2**config.downsamples
        self.head = nn.Sequential(
            nn.Linear(64 * grid**2 + 1, 128), nn.ReLU(inplace=True), nn.Linear(128, 5)
        )

    def forward(self, windows: torch.Tensor, log_scales: torch.Tensor) -> torch.Tensor:
        """``(K, 3, win, win)`` RGB in 0..255 and their ``(K,)`` ``crops.log_scales`` →
        ``(K, 5)``: the logit and the box."""
        dtype = next(self.parameters()).dtype  # float32, or bfloat16 (``Detector``)
        x = windows.to(dtype) * (1.0 / 127.5) - 1.0
        features = self.body(x).flatten(1)
        out: torch.Tensor = self.head(torch.cat([features, log_scales[:, None].to(dtype)], dim=1))
        return out


class CenterNet(nn.Module):
    """Backbone (strides 2-16), a top-down merge to the output stride and the 5-channel head."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        super().__init__()
        self.config = config or DetectorConfig()
        c2, c4, c8, c16 = self.config.channels
        h = self.config.head_channels
        self.stage2 = nn.Sequential(_conv(3, c2, 2), _conv(c2, c2))
        self.stage4 = nn.Sequential(_conv(c2, c4, 2), _conv(c4, c4))
        self.stage8 = nn.Sequential(_conv(c4, c8, 2), _conv(c8, c8))
        self.stage16 = nn.Sequential(_conv(c8, c16, 2), _conv(c16, c16))
        self.lat16 = nn.Conv2d(c16, h, 1)
        self.lat8 = nn.Conv2d(c8, h, 1)
        self.lat4 = nn.Conv2d(c4, h, 1)
        self.lat2 = nn.Conv2d(c2, h, 1) if self.config.stride == 2 else None
        self.neck = _conv(h, h)
        self.heat = nn.Conv2d(h, 1, 1)
        self.regress = nn.Conv2d(h, 4, 1)
        r = self.config.refine_channels
        self.refine = EdgeHead(c2, h, r) if r else None
        crop_stage = self.config.crop_stage
        self.crops = CropNet(crop_stage) if crop_stage is not None else None
        heat_bias, regress_bias = self.heat.bias, self.regress.bias
        assert heat_bias is not None and regress_bias is not None  # nn.Conv2d(bias=True)
        nn.init.zeros_(self.regress.weight)
        with torch.no_grad():
            heat_bias.fill_(-math.log((1 - PRIOR) / PRIOR))
            regress_bias[:2] = math.log(8.0)  # a typical box size, in pixels
            regress_bias[2:] = 0.5  # the cell centre

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(N, 3, H, W)`` RGB in 0..255 (any dtype) → ``(N, 5, ceil(H/s), ceil(W/s))``."""
        return self.features(images).outputs

    def features(self, images: torch.Tensor) -> Features:
        """The outputs and the maps the edge head reads (``refine_logits``)."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ImageError(f"expected (N, 3, H, W) RGB, got {tuple(images.shape)}")
        height, width = images.shape[2], images.shape[3]
        dtype = next(self.parameters()).dtype  # float32, or bfloat16 (``Detector``)
        x = images.to(dtype) * (1.0 / 127.5) - 1.0
        pad_h = (PAD_MULTIPLE - height % PAD_MULTIPLE) % PAD_MULTIPLE  # positive operands
        pad_w = (PAD_MULTIPLE - width % PAD_MULTIPLE) % PAD_MULTIPLE  # (see below)
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h))  # 0 is mid-grey after normalising
        f2 = self.stage2(x)
        f4 = self.stage4(f2)
        f8 = self.stage8(f4)
        f16 = self.stage16(f8)
        top = F.interpolate(self.lat16(f16), scale_factor=2.0, mode="nearest") + self.lat8(f8)
        top = F.interpolate(top, scale_factor=2.0, mode="nearest") + self.lat4(f4)
        if self.lat2 is not None:
            top = F.interpolate(top, scale_factor=2.0, mode="nearest") + self.lat2(f2)
        y = self.neck(top)
        out = torch.cat([self.heat(y), self.regress(y)], dim=1)
        stride = self.config.stride
        # All cropped to the image's own size (views, no copies): beyond it a window
        # reads zeros, on every side alike, not the padding to a multiple of 16. The
        # ceiling divisions add before dividing, so that an exported graph, whose
        # integer division truncates, crops as Python's floor division does.
        rows, cols = (height + stride - 1) // stride, (width + stride - 1) // stride
        return Features(
            out[:, :, :rows, :cols],
            x[:, :, :height, :width],
            f2[:, :, : (height + 1) // 2, : (width + 1) // 2],
            y[:, :, :rows, :cols],
        )

    def refine_logits(
        self, features: Features, windows: list[tuple[int, int, int]]
    ) -> torch.Tensor:
        """``(K, win, win)`` edge logits, one window per ``(image index, x0, y0)``."""
        if self.refine is None:
            raise DetectorError("this model has no edge head (refine_channels is 0)")
        win = self.config.refine_window
        crops = [
            torch.cat(
                [
                    crop_window(features.pixels, 1, n, x0, y0, win),
                    crop_window(features.stride2, 2, n, x0, y0, win),
                    crop_window(features.head, self.config.stride, n, x0, y0, win),
                ]
            )
            for n, x0, y0 in windows
        ]
        return self.refine(torch.stack(crops))


def fold_batchnorm(model: CenterNet) -> CenterNet:
    """A copy for inference with every BatchNorm folded into the conv before it.

    In eval mode a BatchNorm is a fixed per-channel scale and shift, so it can live
    in the conv's weights and bias: the same outputs (to float rounding) with a
    third fewer ops per frame, which matters at 160x120 where per-op overhead is a
    large share of the ~2 ms.
    """
    folded = copy.deepcopy(model).eval()  # a copy of the modules, whatever they are
    for block in folded.modules():
        if not (isinstance(block, nn.Sequential) and len(block) == 3):
            continue
        conv, bn = block[0], block[1]
        if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
            continue
        assert bn.running_var is not None and bn.running_mean is not None
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        fused = nn.Conv2d(
            conv.in_channels,
            conv.out_channels,
            conv.kernel_size,  # type: ignore[arg-type]
            conv.stride,  # type: ignore[arg-type]
            conv.padding,  # type: ignore[arg-type]
            conv.dilation,  # type: ignore[arg-type]
            conv.groups,
            bias=True,
        )
        with torch.no_grad():
            fused.weight.copy_(conv.weight * scale[:, None, None, None])
            fused.bias.copy_(bn.bias - bn.running_mean * scale)  # type: ignore[union-attr]
        block[0], block[1] = fused, nn.Identity()
    return folded.eval()


def compile_for_inference(model: CenterNet, example: torch.Tensor) -> torch.jit.ScriptModule:
    """``model``'s forward and ``peak_tensors`` as one frozen TorchScript graph for frames
    of ``example``'s size: frames in, ``(scores, boxes)`` out.

    Why: at 160x120 a forward pass is ~25 small ops and decoding ~15 more, and eager
    PyTorch's overhead per op is a large share of the ~2 ms. Tracing records the ops
    once and freezing makes the weights constants (with the weights channels-last, as
    the frames arrive from numpy): measured side by side at batch 1 and one thread,
    0.75-0.8x the eager time; at batch 16, where the overhead is shared, 0.95x. Taking
    the peaks inside the graph saves another ~0.15 ms a frame on a frame with a drone.
    The results are the eager model's (tested). A trace keeps the padding and cropping
    of ``example``'s height and width, so it is only valid for frames of that size (any
    batch size).

    TorchScript is deprecated in favour of ``torch.compile``, which needs a C++
    toolchain where it runs (the slim images have none) and compiles for far longer;
    the pinned torch keeps TorchScript, and ``Detector(compiled=False)`` runs eagerly.
    """
    channels_last = copy.deepcopy(model).eval()
    channels_last.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # the size checks, fixed
        warnings.simplefilter("ignore", DeprecationWarning)  # see above
        traced = torch.jit.trace(_Peaks(channels_last).eval(), example, check_trace=False)
        return torch.jit.freeze(traced)


def compile_crop_stage(
    crops: CropNet, windows: torch.Tensor, scales: torch.Tensor
) -> torch.jit.ScriptModule:
    """The crop stage as a frozen TorchScript graph, for any number of windows.

    Why: one window is ~20 small ops, and eager PyTorch's overhead per op, with the
    weights reordered for oneDNN on every call, is a large share of a window's time
    (one window: 0.46-0.54 against 0.64 ms eagerly in bfloat16, 0.68-0.78 against 1.08
    in float32; docs/detector.md, "Detector latency"). Nothing in its forward
    depends on the window count, so one trace serves every count (tested).
    """
    channels_last = copy.deepcopy(crops).eval()
    channels_last.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # see compile_for_inference
        return torch.jit.freeze(torch.jit.trace(channels_last, (windows, scales)))


Graph = torch.jit.ScriptModule | OnnxGraph
"""A compiled graph of either runtime: both are called with torch tensors."""


class _Peaks(nn.Module):
    """A model whose outputs are its ``peak_tensors``: what ``compile_for_inference``
    traces, and what ``Detector`` runs eagerly for sizes without a graph."""

    def __init__(self, model: CenterNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        config = self.model.config
        return peak_tensors(self.model(images), config.top_k, config.stride)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def peak_tensors(
    outputs: torch.Tensor, top_k: int = 10, stride: int = 4
) -> tuple[torch.Tensor, torch.Tensor]:
    """The best ``top_k`` heatmap peaks of raw model outputs: ``(N, k)`` confidences,
    best first, and their ``(N, k, 4)`` boxes in input pixels.

    A cell is a peak when its heatmap is the maximum of its 3x3 neighbourhood, so one
    object gives one box without IoU-based NMS. Tensor ops only, with no threshold, so
    that a compiled graph can hold them (``compile_for_inference``); ``detections``
    applies the threshold.
    """
    if outputs.ndim != 4 or outputs.shape[1] != 5:
        raise ValueError(f"expected (N, 5, h, w) outputs, got {tuple(outputs.shape)}")
    outputs = outputs.float()
    # A compiled graph's outputs are channels-last, and max_pool2d over a one-channel
    # channels-last map is 4x slower than over a contiguous one (80 against 18 us).
    heat = torch.sigmoid(outputs[:, 0:1].contiguous())
    peaks = heat * (F.max_pool2d(heat, 3, stride=1, padding=1) == heat)
    n, w = outputs.shape[0], outputs.shape[3]
    k = min(top_k, outputs.shape[2] * w)
    scores, indices = peaks.flatten(1).topk(k, dim=1)
    r = outputs[:, 1:5].flatten(2).gather(2, indices[:, None, :].expand(n, 4, k))
    cx = (torch.remainder(indices, w) + r[:, 2]) * stride
    cy = (torch.div(indices, w, rounding_mode="floor") + r[:, 3]) * stride
    half_w = torch.exp(r[:, 0].clamp(max=8.0)) / 2.0
    half_h = torch.exp(r[:, 1].clamp(max=8.0)) / 2.0
    boxes = torch.stack([cx - half_w, cy - half_h, cx + half_w, cy + half_h], dim=2)
    return scores, boxes


def detections(
    scores: torch.Tensor, boxes: torch.Tensor, threshold: float
) -> list[list[Detection]]:
    """The peaks of ``peak_tensors`` whose confidence reaches ``threshold``, per image."""
    return [
        [
            Detection(x_low, y_low, x_high, y_high, confidence)
            for confidence, (x_low, y_low, x_high, y_high) in zip(
                row_scores, row_boxes, strict=True
            )
            if confidence >= threshold  # False for NaN: broken weights give no box
        ]
        for row_scores, row_boxes in zip(scores.tolist(), boxes.tolist(), strict=True)
    ]


def decode(
    outputs: torch.Tensor, threshold: float, top_k: int = 10, stride: int = 4
) -> list[list[Detection]]:
    """Boxes of raw model outputs, per image, best first (``peak_tensors``, thresholded)."""
    return detections(*peak_tensors(outputs, top_k, stride), threshold)


# ---- weights files ---------------------------------------------------------------------------


def save_weights(path: Path | str, model: CenterNet, extra: dict[str, Any] | None = None) -> None:
    """Config + state_dict in one file, written atomically (tmp file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": WEIGHTS_FORMAT,
        "config": model.config.model_dump(mode="json"),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": extra or {},
    }
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def _read_payload(path: Path) -> dict[str, Any]:
    """A weights file's dict, checked for its format; safe to load (``weights_only``)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise WeightsError(f"{path}: no such weights file") from exc
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        raise WeightsError(f"{path}: not a readable weights file ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"{path}: not a {WEIGHTS_FORMAT} weights file")
    return payload


def weights_extra(path: Path | str) -> dict[str, Any]:
    """The record saved beside a weights file's model (``save_weights``'s ``extra``)."""
    extra: dict[str, Any] = _read_payload(Path(path)).get("extra") or {}
    return extra


def load_weights(path: Path | str) -> CenterNet:
    """The model of a weights file, in eval mode."""
    path = Path(path)
    payload = _read_payload(path)
    try:
        config = DetectorConfig.model_validate(payload["config"])
        model = CenterNet(config)
        model.load_state_dict(payload["state_dict"])
    except (ValidationError, RuntimeError, KeyError) as exc:
        raise WeightsError(f"{path}: weights do not match the model ({exc})") from exc
    return model.eval()


class Detector:
    """Inference on numpy frames: ``detect(image_rgb)`` → boxes in that image's pixels.

    Runs under ``torch.inference_mode`` and never touches the thread count: a service
    sets ``torch.set_num_threads(1)`` per worker process itself. With ``compiled`` (and
    no edge head in use) the first frame of each size compiles a graph for that size
    (``compile_for_inference``), for the first ``COMPILED_SIZES`` sizes seen, and the
    first window compiles the crop stage's (``compile_crop_stage``).

    ``precision`` is the arithmetic of the convolutions: ``auto`` (the default) runs
    them in bfloat16 where the CPU has it natively (``detector_service.cpu``), where
    on the dev machine both stages took 0.58-0.79 times float32's time with the same
    detection rate on the card's test split to one drone; the weights stay float32 on
    disk and the boxes and confidences come out as float32 either way.

    ``runtime`` is what runs the compiled graphs: ``auto`` (the default) exports them
    to ONNX Runtime in float32 where it is installed (``detector_service.onnx_graphs``:
    0.56-0.63 times the TorchScript graphs' time on one core of an AVX2 CPU), and
    keeps TorchScript in bfloat16.
    """

    def __init__(
        self,
        model: CenterNet,
        refine: bool = True,
        compiled: bool = True,
        crop_stage: bool = True,
        precision: RequestedPrecision = "auto",
        runtime: RequestedRuntime = "auto",
    ) -> None:
        self.precision: Precision = resolve_precision(precision)
        """The convolutions' arithmetic, ``auto`` made definite for this CPU."""
        self.runtime: Runtime = resolve_runtime(runtime, self.precision, compiled)
        """What runs the compiled graphs, ``auto`` made definite (``RuntimeUnavailable``
        where one asked for by name cannot run here)."""
        folded = fold_batchnorm(model)
        self.model = folded.to(torch.bfloat16) if self.precision == "bf16" else folded
        self.config = model.config
        self.refine = refine and model.refine is not None
        """Snap small boxes with the edge head (when the weights have one)."""
        self.crop_stage = crop_stage and model.crops is not None
        """Look again at the best peaks with the crop stage (when the weights have one)."""
        stage = model.config.crop_stage
        alone = stage.first_stage_threshold if stage is not None and not self.crop_stage else None
        self.default_threshold = model.config.threshold if alone is None else alone
        """The threshold when a call gives none: the first stage's own with its crop stage
        switched off, since a peak's confidence is not on the two stages' scale."""
        windows = stage.top_k if stage is not None and self.crop_stage else model.config.top_k
        self.max_boxes = min(windows, model.config.top_k)
        """The most boxes a frame gets: the peaks decoded, or the crop stage's windows."""
        self.compiled = compiled
        self.eager = _Peaks(self.model).eval()
        """``peak_tensors`` of the folded model, eagerly: the forward every graph traces."""
        self.graphs: dict[tuple[int, int], Graph] = {}
        """The compiled graph of each frame size (height, width) seen so far."""
        self.crop_graph: Graph | None = None
        """The crop stage's compiled graph, once a window has been looked at."""
        self._compiling = threading.Lock()
        """Held while a graph is made: the service's threads share one ``Detector``,
        and each graph is made once."""
        self.parameters = count_parameters(model)
        """Of the trained model (folding drops the BatchNorm parameters)."""

    @classmethod
    def from_file(cls, path: Path | str) -> Detector:
        return cls(load_weights(path))

    def warm_up(self, width: int, height: int) -> None:
        """Make the graphs a ``width`` x ``height`` frame needs, the crop stage's too, now
        rather than on the first frame: exporting them to ONNX Runtime takes up to a
        second on the first graph of a process, a long first request for a client with
        a timeout."""
        grey = np.full((height, width, 3), 128, dtype=np.uint8)
        self.detect(grey, threshold=1e-6)  # every peak over 1e-12: every window is looked at

    def detect(self, image_rgb: np.ndarray, threshold: float | None = None) -> list[Detection]:
        return self.detect_batch([image_rgb], threshold)[0]

    def detect_batch(
        self, images_rgb: list[np.ndarray], threshold: float | None = None
    ) -> list[list[Detection]]:
        """Frames of one size (H, W, 3) uint8, as one batch."""
        if not images_rgb:
            return []
        shape = images_rgb[0].shape
        for img in images_rgb:
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ImageError(f"expected (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
            if img.shape != shape:
                raise ImageError("all frames of a batch must have the same size")
        batch = torch.from_numpy(np.stack(images_rgb)).permute(0, 3, 1, 2)
        t = self.default_threshold if threshold is None else threshold
        with torch.inference_mode():
            if self.crop_stage:
                return self._looked_again(images_rgb, *self._peaks(batch), t)
            if not self.refine:
                return detections(*self._peaks(batch), t)
            features = self.model.features(batch)
            found = decode(features.outputs, t, self.config.top_k, self.config.stride)
            return self._refined(features, found, shape[1], shape[0])

    def _peaks(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``peak_tensors`` of the batch, from the compiled graph of its frame size."""
        size = (int(batch.shape[2]), int(batch.shape[3]))
        graph = self.graphs.get(size)
        if graph is None and self.compiled and len(self.graphs) < COMPILED_SIZES:
            with self._compiling:
                graph = self.graphs.get(size)  # another thread may have made it
                if graph is None and len(self.graphs) < COMPILED_SIZES:
                    graph = self.graphs[size] = self._first_stage_graph(batch[:1])
        scores, boxes = (self.eager if graph is None else graph)(batch)
        return scores, boxes

    def _first_stage_graph(self, example: torch.Tensor) -> Graph:
        """The first stage and its decoding compiled for frames of ``example``'s size,
        in this detector's runtime."""
        if self.runtime == "onnxruntime":
            return export_graph(_Peaks(self.model), (example,), ("images",), ("scores", "boxes"))
        return compile_for_inference(self.model, example)

    def _crop_stage_graph(
        self, crops: CropNet, windows: torch.Tensor, scales: torch.Tensor
    ) -> Graph:
        """The crop stage compiled for any number of windows, in this detector's runtime."""
        if self.runtime == "onnxruntime":
            return export_graph(crops, (windows, scales), ("windows", "scales"), ("out",))
        return compile_crop_stage(crops, windows, scales)

    def _refined(
        self, features: Features, found: list[list[Detection]], width: int, height: int
    ) -> list[list[Detection]]:
        """``found`` with each small box replaced by the edge head's box, where it has one."""
        win, largest = self.config.refine_window, self.config.refine_max_size
        windows: list[tuple[int, int, int]] = []
        which: list[tuple[int, int]] = []
        for n, dets in enumerate(found):
            for k, d in enumerate(dets):
                if max(d.x_high - d.x_low, d.y_high - d.y_low) <= largest:
                    cx, cy = (d.x_low + d.x_high) / 2.0, (d.y_low + d.y_high) / 2.0
                    windows.append((n, *window_origin(cx, cy, win, width, height)))
                    which.append((n, k))
        if not windows:
            return found
        logits = self.model.refine_logits(features, windows)
        result = [list(dets) for dets in found]
        for (n, k), (_, x0, y0), window in zip(which, windows, logits, strict=True):
            d = found[n][k]
            box = box_from_logits(window, x0, y0, d.box())
            if box is not None:
                result[n][k] = Detection(*box, confidence=d.confidence)
        return result

    def _looked_again(
        self,
        images_rgb: list[np.ndarray],
        scores: torch.Tensor,
        boxes: torch.Tensor,
        threshold: float,
    ) -> list[list[Detection]]:
        """Each frame's best peaks scored and boxed again by the crop stage.

        A box's confidence is the geometric mean of the two stages' (both must agree,
        measured the best of the ways tried to join them), so only a peak of at least
        ``threshold**2`` can reach ``threshold``: the others cost no window.
        """
        stage, crops = self.config.crop_stage, self.model.crops
        assert stage is not None and crops is not None  # self.crop_stage says so
        first, peak_boxes = scores.float().numpy(), boxes.float().numpy()
        owners: list[np.ndarray] = []
        kept_scores: list[np.ndarray] = []
        centres: list[np.ndarray] = []
        sides: list[np.ndarray] = []
        windows: list[np.ndarray] = []
        for n, image in enumerate(images_rgb):
            keep = np.flatnonzero(first[n, : stage.top_k] >= threshold * threshold)
            centre, side = peak_windows_geometry(stage, peak_boxes[n, keep])
            owners.append(np.full(len(keep), n))
            kept_scores.append(first[n, keep])
            centres.append(centre)
            sides.append(side)
            windows.append(crop_windows(image, centre, side, stage.window))
        found: list[list[Detection]] = [[] for _ in images_rgb]
        side_all = np.concatenate(sides)
        if len(side_all) == 0:
            return found
        centre_all = np.concatenate(centres)
        pixels = torch.from_numpy(np.concatenate(windows)).permute(0, 3, 1, 2)
        scales = torch.from_numpy(log_scales(side_all, stage.window))
        if self.crop_graph is None and self.compiled:
            with self._compiling:
                if self.crop_graph is None:  # another thread may have made it
                    self.crop_graph = self._crop_stage_graph(crops, pixels, scales)
        out = (crops if self.crop_graph is None else self.crop_graph)(pixels, scales)
        out = out.float().numpy()
        second = 1.0 / (1.0 + np.exp(-out[:, 0].astype(np.float64)))
        confidence = np.sqrt(np.concatenate(kept_scores) * second)
        box_all = boxes_from_window(out[:, 1:], centre_all, side_all, stage.window)
        owner = np.concatenate(owners)
        for k in np.argsort(-confidence, kind="stable"):
            if confidence[k] >= threshold:  # False for NaN, as in ``detections``
                x_low, y_low, x_high, y_high = box_all[k].tolist()
                found[int(owner[k])].append(
                    Detection(x_low, y_low, x_high, y_high, float(confidence[k]))
                )
        return found
