"""Requests and responses of the detector service (``/v1/detect...``).

Boxes on this wire are in **pixels of the image that was sent** (x to the right,
y downwards, ``x_low < x_high``, clipped to the image), unlike the sim's
observations, which are normalised: a detector is asked about one image and
answers about that image, and the answer carries ``width`` and ``height`` so a
caller can normalise (``DetectedBox.normalised``) without remembering the size.

Image bodies are raw bytes, not JSON: ``image/png``, ``image/jpeg``, or raw RGB
(``application/octet-stream`` or ``image/x-raw-rgb``: H x W x 3 uint8, row-major,
R G B per pixel, no header) with the shape given in the query string.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from shared_schemas.config import WireModel

DETECTOR_CLASSES = ("drone",)
PNG = "image/png"
JPEG = "image/jpeg"
RAW_TYPES = ("application/octet-stream", "image/x-raw-rgb")
"""Media types of a raw RGB body (the second names what it is; both are accepted)."""
IMAGE_TYPES = (PNG, JPEG, *RAW_TYPES)

Threshold = Annotated[float, Field(gt=0.0, lt=1.0, allow_inf_nan=False)]
Side = Annotated[int, Field(ge=1, le=65535)]


class DetectQuery(WireModel):
    """Query string of ``POST /v1/detect``."""

    threshold: Threshold | None = Field(
        None, description="confidence threshold in (0, 1); the model's default if absent"
    )
    width: Side | None = Field(None, description="raw RGB only: image width, px")
    height: Side | None = Field(None, description="raw RGB only: image height, px")


class BatchDetectQuery(WireModel):
    """Query string of ``POST /v1/detect/batch``: a stack of ``count`` raw RGB frames."""

    threshold: Threshold | None = Field(
        None, description="confidence threshold in (0, 1); the model's default if absent"
    )
    width: Side = Field(description="width of every frame, px")
    height: Side = Field(description="height of every frame, px")
    count: int = Field(ge=1, le=1024, description="frames in the body, back to back")


class DetectedBox(WireModel):
    """One detection, in pixels of the image sent."""

    x_low: float
    y_low: float
    x_high: float
    y_high: float
    confidence: float = Field(ge=0.0, le=1.0)
    label: Literal["drone"] = "drone"

    def normalised(self, width: int, height: int) -> tuple[float, float, float, float]:
        """The box in the project's normalised image coordinates (see ``shared_schemas.sim``)."""
        return (self.x_low / width, self.y_low / height, self.x_high / width, self.y_high / height)


class DetectResponse(WireModel):
    """Answer to ``POST /v1/detect``: the image's size and its boxes, best first."""

    width: int
    height: int
    boxes: list[DetectedBox]
    latency_ms: float = Field(
        description="server-side time from the body read to the answer (decode + inference), ms"
    )


class BatchDetectResponse(WireModel):
    """Answer to ``POST /v1/detect/batch``: one result per frame, in order."""

    results: list[DetectResponse]
    latency_ms: float = Field(description="server-side time for the whole batch, ms")


Precision = Literal["fp32", "bf16"]
"""The arithmetic a detector's convolutions run in (``detector_service.cpu`` picks it)."""

Runtime = Literal["torch", "onnxruntime"]
"""What runs a detector's compiled graphs (``detector_service.onnx_graphs`` picks it)."""

RequestedRuntime = Literal["auto", "torch", "onnxruntime"]
"""What a caller asks for: ``auto`` is ONNX Runtime for float32 where it is installed,
else PyTorch's TorchScript graphs."""


class ModelInfo(WireModel):
    name: str
    parameters: int
    weights: str = Field(description="file name of the weights served")
    weights_sha256: str
    train_size: tuple[int, int] = Field(description="(width, height) the model was trained at")
    stride: int
    default_threshold: float
    top_k: int = Field(description="most boxes returned per image")
    edge_head: bool = Field(
        False, description="whether small boxes are snapped to whole pixels by an edge head"
    )
    crop_stage: bool = Field(
        False,
        description="whether the best peaks are scored and boxed again by a crop stage",
    )
    precision: Precision = Field(
        "fp32",
        description="the arithmetic the convolutions run in: bf16 where the CPU has it natively",
    )
    runtime: Runtime = Field(
        "torch",
        description="what runs the compiled graphs: onnxruntime for float32 where it is "
        "installed (faster on one core), else PyTorch's TorchScript",
    )


class DetectorLimits(WireModel):
    max_body_bytes: int
    max_pixels: int = Field(description="largest width x height of one image")
    max_batch: int


class DetectorInfo(WireModel):
    """Answer to ``GET /v1/info``."""

    service: str
    version: str
    protocol_version: str
    model: ModelInfo
    classes: list[str]
    input_types: list[str] = Field(description="media types POST /v1/detect accepts")
    raw_layout: str
    box_units: Literal["pixels"] = "pixels"
    limits: DetectorLimits
    torch_threads: int = Field(description="torch intra-op threads of the worker that answered")
