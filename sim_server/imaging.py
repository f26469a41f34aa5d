"""Frames as bytes: PNG/JPEG encoding and box overlays for humans."""

from __future__ import annotations

import cv2
import numpy as np

from sim_server.camera import PixelBox

TRUE_BOX_BGR = (60, 220, 60)
OBSERVED_BOX_BGR = (40, 40, 230)
MEDIA_TYPES = {"png": "image/png", "jpeg": "image/jpeg"}


def draw_box(rgb: np.ndarray, box: PixelBox, color_bgr: tuple[int, int, int]) -> np.ndarray:
    """A copy of ``rgb`` with ``box`` outlined (colour given as B, G, R like OpenCV)."""
    out = rgb.copy()
    x0, y0, x1, y1 = (round(v) for v in box)
    r, g, b = color_bgr[2], color_bgr[1], color_bgr[0]
    cv2.rectangle(out, (x0, y0), (max(x0, x1 - 1), max(y0, y1 - 1)), (r, g, b), 1)
    return out


def encode(rgb: np.ndarray, fmt: str, jpeg_quality: int = 90) -> bytes:
    """RGB frame -> PNG or JPEG bytes."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if fmt == "jpeg":
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    else:
        ok, data = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {rgb.shape} frame as {fmt}")
    return bytes(data)
