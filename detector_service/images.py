"""Request bodies to RGB frames: PNG/JPEG via OpenCV, raw RGB by reshaping.

Why the headers are read by hand before OpenCV sees the bytes: ``cv2.imdecode``
allocates the whole image first, so a 100 kB PNG declaring 50 MP would cost
150 MB before any check could run. The PNG IHDR and the JPEG SOF segment give
the size in a few bytes; the pixel limit is applied to those. The same headers
give clear messages for the usual client mistakes (empty, truncated, not an
image, the wrong ``Content-Type``), where OpenCV would only say "None".
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from detector_service.errors import (
    BadImage,
    BadShape,
    EmptyBody,
    ImageTooLarge,
    UnsupportedMediaType,
    query_field,
)
from shared_schemas.detector import IMAGE_TYPES, JPEG, PNG, RAW_TYPES

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"IEND\xaeB`\x82"
"""The last chunk's type and CRC: a PNG without them was cut short."""
JPEG_SOI = b"\xff\xd8"
JPEG_EOI = b"\xff\xd9"
JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
"""Start-of-frame markers (baseline, progressive, ...); C4/C8/CC are DHT/JPG/DAC."""
JPEG_STANDALONE = frozenset(range(0xD0, 0xD8)) | {0x01}
"""Markers without a length field (restart markers, TEM)."""
DECODE_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
"""3-channel 8-bit whatever the file holds; EXIF rotation ignored so the size is the header's."""


def check_pixels(width: int, height: int, max_pixels: int) -> None:
    if width * height > max_pixels:
        raise ImageTooLarge(
            f"the image is {width}x{height} = {width * height} pixels; "
            f"this server takes at most {max_pixels}"
        )


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk, or ``BadImage``."""
    if not data.startswith(PNG_SIGNATURE):
        raise BadImage(f"the body is not a PNG ({_looks_like(data)}), but was sent as {PNG}")
    if len(data) < 33 or data[12:16] != b"IHDR":  # signature, IHDR (8 + 13 + 4 CRC)
        raise BadImage("truncated PNG: the header (IHDR chunk) is incomplete")
    width, height = struct.unpack(">II", data[16:24])
    if width == 0 or height == 0:
        raise BadImage(f"the PNG header declares an empty {width}x{height} image")
    return width, height


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame segment, or ``BadImage``."""
    if not data.startswith(JPEG_SOI):
        raise BadImage(f"the body is not a JPEG ({_looks_like(data)}), but was sent as {JPEG}")
    i = 2
    # Each segment is at least 2 bytes, so this loop ends within len(data) / 2 steps.
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise BadImage(f"corrupt JPEG: expected a marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker in JPEG_STANDALONE:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if length < 2:
            raise BadImage(f"corrupt JPEG: segment of length {length} at byte {i}")
        if marker in JPEG_SOF:
            if i + 9 > len(data):
                break
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            if width == 0 or height == 0:
                raise BadImage(f"the JPEG header declares an empty {width}x{height} image")
            return width, height
        if marker == 0xDA:  # start of scan before any frame header
            raise BadImage("corrupt JPEG: image data before the frame header")
        i += 2 + length
    raise BadImage("truncated JPEG: no frame header (SOF segment) in the body")


def _looks_like(data: bytes) -> str:
    """A short guess at what a body really is, for error messages."""
    if data.startswith(PNG_SIGNATURE):
        return "it is a PNG"
    if data.startswith(JPEG_SOI):
        return "it is a JPEG"
    if data[:1] in (b"{", b"["):
        return "it looks like JSON"
    return f"it starts with {data[:8].hex(' ') or 'nothing'}"


def decode_encoded(data: bytes, media_type: str, max_pixels: int) -> np.ndarray:
    """A PNG or JPEG body as an (H, W, 3) uint8 RGB frame."""
    if media_type == PNG:
        width, height = png_size(data)
        check_pixels(width, height, max_pixels)
        if data.rfind(PNG_IEND) < 0:
            raise BadImage("truncated PNG: no IEND chunk at the end")
    else:
        width, height = jpeg_size(data)
        check_pixels(width, height, max_pixels)
        # libjpeg pads a cut-short image with grey and calls it a warning: refuse it here.
        if not data.rstrip(b"\x00").endswith(JPEG_EOI):
            raise BadImage("truncated JPEG: no end-of-image marker")
    kind = "PNG" if media_type == PNG else "JPEG"
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), DECODE_FLAGS)
    if bgr is None:
        raise BadImage(f"corrupt {kind}: OpenCV could not decode its image data")
    if bgr.shape[:2] != (height, width):
        raise BadImage(
            f"corrupt {kind}: decoded {bgr.shape[1]}x{bgr.shape[0]}, header says {width}x{height}"
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_raw(
    data: bytes, width: int | None, height: int | None, max_pixels: int, count: int | None = None
) -> np.ndarray:
    """A raw RGB body as a read-only (count, H, W, 3) uint8 array.

    ``count`` is the batch endpoint's frame count; ``None`` means one frame (and the
    error then does not name a ``count`` parameter that endpoint does not have).
    """
    missing = [name for name, v in (("width", width), ("height", height)) if v is None]
    if missing:
        raise BadShape(
            f"a raw RGB body needs the {' and '.join(missing)} query parameter(s)",
            [query_field(m, "required for a raw RGB body", "missing") for m in missing],
        )
    assert width is not None and height is not None
    check_pixels(width, height, max_pixels)
    if not data:
        raise EmptyBody("the body is empty: send the raw RGB bytes as the body")
    frames = 1 if count is None else count
    expected = frames * height * width * 3
    if len(data) != expected:
        what = "a" if count is None else f"{count} frame(s) of"
        fields = ["width", "height"] if count is None else ["count", "width", "height"]
        raise BadShape(
            f"the body is {len(data)} bytes; {what} {width}x{height} RGB "
            f"(H x W x 3 uint8) is {expected} bytes",
            [query_field(f, "does not match the body's length", "shape_mismatch") for f in fields],
        )
    return np.frombuffer(data, dtype=np.uint8).reshape(frames, height, width, 3)


def decode_body(
    data: bytes, media_type: str, width: int | None, height: int | None, max_pixels: int
) -> np.ndarray:
    """The one frame of a ``POST /v1/detect`` body, whatever its declared type."""
    if not data:
        raise EmptyBody("the body is empty: send the image (PNG, JPEG or raw RGB) as the body")
    if media_type in RAW_TYPES:
        return decode_raw(data, width, height, max_pixels)[0]
    if media_type not in (PNG, JPEG):
        raise UnsupportedMediaType(
            f"send the image as one of {', '.join(IMAGE_TYPES)} "
            f"(got {media_type or 'no content type'!r})"
        )
    given = [name for name, v in (("width", width), ("height", height)) if v is not None]
    if given:
        raise BadShape(
            f"{' and '.join(given)} describe raw RGB bodies only; a {media_type} carries its size",
            [query_field(g, f"not allowed with {media_type}", "extra_forbidden") for g in given],
        )
    return decode_encoded(data, media_type, max_pixels)
