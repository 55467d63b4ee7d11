"""Box coordinates on the 0–1000 grid that Qwen-VL and InternVL write their boxes in, and the image size of a
family that keeps the source's aspect ratio: one definition for the VLM family modules (``models/vlm``)."""

from __future__ import annotations

from collections.abc import Sequence


def to_1000(v: float, side: int) -> int:
    """A pixel coordinate on a side of ``side`` px -> an integer on 0–1000 (clipped)."""
    return int(min(max(round(v / side * 1000), 0), 1000))


def normalize_1000(xyxy: Sequence[float], size: tuple[int, int]) -> list[int]:
    """Pixel xyxy on an image of ``size = (width, height)`` -> integers on 0–1000."""
    (x1, y1, x2, y2), (w, h) = xyxy, size
    return [to_1000(x1, w), to_1000(y1, h), to_1000(x2, w), to_1000(y2, h)]


def from_1000(coords: Sequence[float], size: tuple[int, int]) -> list[float]:
    """0–1000 xyxy -> pixels on an image of ``size = (width, height)``."""
    x1, y1, x2, y2 = coords
    sx, sy = size[0] / 1000.0, size[1] / 1000.0
    return [x1 * sx, y1 * sy, x2 * sx, y2 * sy]


def aspect_kept_size(width: int, height: int, image_size: int) -> tuple[int, int]:
    """Longest side ``image_size`` px, the source's aspect ratio to the pixel."""
    s = image_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))
