"""Box formats per target VLM, and the Qwen2-VL/Qwen2.5-VL ``smart_resize`` rule.

Boxes are stored model-agnostically: pixel ``[x1, y1, x2, y2]`` on the **original** image plus that
image's size ``(width, height)``. They are rendered into text per target model at build time:

=============  ==========================  ==================================================================
``box_format``  text inside ``<box>…</box>``  coordinates
=============  ==========================  ==================================================================
``qwen-vl``     ``(x1,y1),(x2,y2)``           normalised to 0–1000 (``round(v / size * 1000)``)
``qwen2-vl``    ``(x1,y1),(x2,y2)``           normalised to 0–1000 (Qwen2-VL grounding convention)
``qwen2.5-vl``  ``[x1, y1, x2, y2]``          absolute pixels on the image **as the Qwen2.5-VL processor
                                              resizes it** (:func:`smart_resize` of the image fed to the
                                              processor, with the configured min/max pixels)
``internvl``    ``[[x1, y1, x2, y2]]``        normalised to 0–1000
=============  ==========================  ==================================================================

Normalised values are rounded half-to-even (Python ``round``) and clipped to ``[0, 1000]``; Qwen2.5-VL
pixel values are rounded and clipped to the resized image.

The inverse, :func:`parse_box` (box text -> pixel xyxy on the original image), lives here too, so one module
owns both directions: ``format_box(parse_box(t, ...), ...) == t`` for every text :func:`format_box` writes, and
a pixel box comes back within half a quantisation step (``size / 1000 / 2`` px, or half a resized pixel).
Parsing is strict about the format's shape (a ``qwen2.5-vl`` model answering ``(x1,y1),(x2,y2)`` is
malformed output) but tolerant of spaces and decimals.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Literal, get_args

BoxFormat = Literal["qwen-vl", "qwen2-vl", "qwen2.5-vl", "internvl"]
BOX_FORMATS: tuple[str, ...] = get_args(BoxFormat)

#: Qwen2-VL / Qwen2.5-VL image processor: 14 px patches merged 2×2, so sides are multiples of 28.
QWEN_FACTOR = 28
QWEN_DEFAULT_MIN_PIXELS = 56 * 56
QWEN_DEFAULT_MAX_PIXELS = 14 * 14 * 4 * 1280


def smart_resize(height: int, width: int, factor: int = QWEN_FACTOR, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                 max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> tuple[int, int]:
    """``(height, width)`` the Qwen2-VL/2.5-VL image processor resizes an image to (pixels).

    The same rule as ``transformers``' ``smart_resize``: both sides multiples of ``factor``, total pixels
    within ``[min_pixels, max_pixels]``, aspect ratio kept as closely as possible.
    """
    if min(height, width) <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    if max(height, width) / min(height, width) > 200:
        raise ValueError(f"absolute aspect ratio must be smaller than 200, got {max(height, width) / min(height, width)}")
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


def qwen_image_tokens(height: int, width: int, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                      max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> int:
    """Number of ``<|image_pad|>`` tokens Qwen2/2.5-VL uses for an image of this size (fed as is)."""
    h, w = smart_resize(height, width, QWEN_FACTOR, min_pixels, max_pixels)
    return (h // 14) * (w // 14) // 4


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


def normalize_1000(xyxy: Sequence[float], size: tuple[int, int]) -> list[int]:
    """Pixel xyxy on an image of ``size = (width, height)`` -> integers on 0–1000."""
    w, h = size
    x1, y1, x2, y2 = xyxy
    return [int(_clip(round(x1 / w * 1000), 0, 1000)), int(_clip(round(y1 / h * 1000), 0, 1000)),
            int(_clip(round(x2 / w * 1000), 0, 1000)), int(_clip(round(y2 / h * 1000), 0, 1000))]


def qwen25_pixels(xyxy: Sequence[float], size: tuple[int, int], fed_size: tuple[int, int] | None = None,
                  min_pixels: int = QWEN_DEFAULT_MIN_PIXELS, max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> list[int]:
    """Pixel xyxy on the original image (``size = (width, height)``) -> absolute pixels on the image the
    Qwen2.5-VL processor sees. ``fed_size`` is the size of the image file given to the processor (after
    any build-time resize; default: the original), which the processor then smart-resizes."""
    fw, fh = fed_size or size
    rh, rw = smart_resize(fh, fw, QWEN_FACTOR, min_pixels, max_pixels)
    w, h = size
    sx, sy = rw / w, rh / h
    x1, y1, x2, y2 = xyxy
    return [int(_clip(round(x1 * sx), 0, rw)), int(_clip(round(y1 * sy), 0, rh)),
            int(_clip(round(x2 * sx), 0, rw)), int(_clip(round(y2 * sy), 0, rh))]


def format_box(xyxy: Sequence[float], size: tuple[int, int], box_format: str, *,
               fed_size: tuple[int, int] | None = None, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
               max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> str:
    """The coordinate text that goes inside ``<box>…</box>`` for ``box_format`` (see the module table).

    ``xyxy``: pixels on the original image of ``size = (width, height)``; ``fed_size``, ``min_pixels``,
    ``max_pixels`` only matter for ``qwen2.5-vl``.
    """
    if box_format in ("qwen-vl", "qwen2-vl"):
        x1, y1, x2, y2 = normalize_1000(xyxy, size)
        return f"({x1},{y1}),({x2},{y2})"
    if box_format == "internvl":
        x1, y1, x2, y2 = normalize_1000(xyxy, size)
        return f"[[{x1}, {y1}, {x2}, {y2}]]"
    if box_format == "qwen2.5-vl":
        x1, y1, x2, y2 = qwen25_pixels(xyxy, size, fed_size, min_pixels, max_pixels)
        return f"[{x1}, {y1}, {x2}, {y2}]"
    raise ValueError(f"unknown box_format {box_format!r}; expected one of {BOX_FORMATS}")


def format_point(xy: Sequence[float], size: tuple[int, int], box_format: str, *,
                 fed_size: tuple[int, int] | None = None, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                 max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> str:
    """A point (e.g. a DriveLM c-tag centre) in the same coordinate convention as :func:`format_box`."""
    x, y = xy
    if box_format in ("qwen-vl", "qwen2-vl"):
        nx, ny, _, _ = normalize_1000((x, y, x, y), size)
        return f"({nx},{ny})"
    if box_format == "internvl":
        nx, ny, _, _ = normalize_1000((x, y, x, y), size)
        return f"[[{nx}, {ny}]]"
    if box_format == "qwen2.5-vl":
        px, py, _, _ = qwen25_pixels((x, y, x, y), size, fed_size, min_pixels, max_pixels)
        return f"[{px}, {py}]"
    raise ValueError(f"unknown box_format {box_format!r}; expected one of {BOX_FORMATS}")


def box_inside(xyxy: Sequence[float], size: tuple[int, int], tol: float = 0.5) -> bool:
    """True when the box is well formed (x1 < x2, y1 < y2) and inside the ``(width, height)`` image
    (``tol`` pixels of slack for rounding)."""
    x1, y1, x2, y2 = xyxy
    w, h = size
    return (-tol <= x1 < x2 <= w + tol) and (-tol <= y1 < y2 <= h + tol)


#: One grounded mention, ``<ref>TEXT</ref><box>COORDS</box>`` (groups: ref text, box text). Tempered: a ref's
#: text never spans another ref tag, a box's never another box tag, so a ref without a box cannot swallow the
#: next ref.
REF_BOX_RE = re.compile(r"<ref>((?:(?!</?ref>).)*?)</ref>\s*<box>((?:(?!</?box>).)*?)</box>", re.S)

_NUM = r"\s*(-?\d+(?:\.\d+)?)\s*"
#: The text inside ``<box>…</box>`` per format (whole-string match; spaces and decimals tolerated).
BOX_TEXT_RE: dict[str, re.Pattern] = {
    "qwen-vl": re.compile(rf"\s*\({_NUM},{_NUM}\)\s*,\s*\({_NUM},{_NUM}\)\s*"),
    "qwen2-vl": re.compile(rf"\s*\({_NUM},{_NUM}\)\s*,\s*\({_NUM},{_NUM}\)\s*"),
    "qwen2.5-vl": re.compile(rf"\s*\[{_NUM},{_NUM},{_NUM},{_NUM}\]\s*"),
    "internvl": re.compile(rf"\s*\[\s*\[{_NUM},{_NUM},{_NUM},{_NUM}\]\s*\]\s*"),
}


def parse_box_text(text: str, box_format: str) -> tuple[float, float, float, float] | None:
    """The four numbers of a ``<box>`` text in ``box_format``'s own coordinates (0–1000, or resized pixels for
    ``qwen2.5-vl``); None when the text does not have the format's shape or the box is inverted (x2 < x1 or
    y2 < y1). A zero-width box is kept: :func:`format_box` writes one for an object under one output unit."""
    if box_format not in BOX_TEXT_RE:
        raise ValueError(f"unknown box_format {box_format!r}; expected one of {BOX_FORMATS}")
    m = BOX_TEXT_RE[box_format].fullmatch(text)
    if m is None:
        return None
    x1, y1, x2, y2 = (float(v) for v in m.groups())
    return (x1, y1, x2, y2) if x2 >= x1 and y2 >= y1 else None


def unformat_box(coords: Sequence[float], size: tuple[int, int], box_format: str, *,
                 fed_size: tuple[int, int] | None = None, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                 max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> list[float]:
    """A box in ``box_format``'s coordinates -> pixel xyxy on the original image of ``size = (width,
    height)``; the inverse of the scaling :func:`format_box` applies (same ``fed_size``/pixel bounds)."""
    w, h = size
    x1, y1, x2, y2 = coords
    if box_format in ("qwen-vl", "qwen2-vl", "internvl"):
        sx, sy = w / 1000.0, h / 1000.0
    elif box_format == "qwen2.5-vl":
        fw, fh = fed_size or size
        rh, rw = smart_resize(fh, fw, QWEN_FACTOR, min_pixels, max_pixels)
        sx, sy = w / rw, h / rh
    else:
        raise ValueError(f"unknown box_format {box_format!r}; expected one of {BOX_FORMATS}")
    return [x1 * sx, y1 * sy, x2 * sx, y2 * sy]


def parse_box(text: str, size: tuple[int, int], box_format: str, *, fed_size: tuple[int, int] | None = None,
              min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
              max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> list[float] | None:
    """The inverse of :func:`format_box`: ``<box>`` text -> pixel xyxy on the original image of ``size``, or
    None for malformed text (:func:`parse_box_text`)."""
    coords = parse_box_text(text, box_format)
    if coords is None:
        return None
    return unformat_box(coords, size, box_format, fed_size=fed_size, min_pixels=min_pixels, max_pixels=max_pixels)
