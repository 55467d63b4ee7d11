"""Box text per target VLM: the builders' and evaluation's entry points, dispatched to the family modules.

Boxes are stored model-agnostically: pixel ``[x1, y1, x2, y2]`` on the **original** image plus that
image's size ``(width, height)``. They are rendered into text per target model at build time by the family
of ``box_format`` (:func:`workbench.models.vlm.get_family`), which owns its convention:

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
pixel values are rounded and clipped to the resized image. ``fed_size`` (the size of the file the processor
is given), ``min_pixels`` and ``max_pixels`` only matter for ``qwen2.5-vl``.

The inverse, :func:`parse_box` (box text -> pixel xyxy on the original image), is here too, so one module
offers both directions: ``format_box(parse_box(t, ...), ...) == t`` for every text :func:`format_box` writes,
and a pixel box comes back within half a quantisation step (``size / 1000 / 2`` px, or half a resized
pixel). Parsing is strict about the format's shape (a ``qwen2.5-vl`` model answering ``(x1,y1),(x2,y2)`` is
malformed output) but tolerant of spaces and decimals. An unknown ``box_format`` raises a ValueError naming
the known ones.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Literal, get_args

from workbench.agent.box_coords import normalize_1000  # re-exported for callers
from workbench.models.vlm import FAMILIES, get_family
from workbench.models.vlm.qwen2_vl import (  # the Qwen processor's rule, re-exported for callers
    QWEN_DEFAULT_MAX_PIXELS,
    QWEN_DEFAULT_MIN_PIXELS,
    QWEN_FACTOR,
    qwen25_pixels,
    qwen_image_tokens,
    smart_resize,
)

__all__ = ["BOX_FORMATS", "BOX_TEXT_RE", "QWEN_DEFAULT_MAX_PIXELS", "QWEN_DEFAULT_MIN_PIXELS", "QWEN_FACTOR",
           "REF_BOX_RE", "BoxFormat", "box_inside", "format_box", "format_point", "normalize_1000", "parse_box",
           "parse_box_text", "qwen25_pixels", "qwen_image_tokens", "smart_resize", "unformat_box"]

#: The config type of ``box_format`` (a Literal, so configs are checked); the registry's names, asserted by
#: tests/models/test_vlm_families.py.
BoxFormat = Literal["qwen-vl", "qwen2-vl", "qwen2.5-vl", "internvl"]
BOX_FORMATS: tuple[str, ...] = get_args(BoxFormat)


def format_box(xyxy: Sequence[float], size: tuple[int, int], box_format: str, *,
               fed_size: tuple[int, int] | None = None, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
               max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> str:
    """The coordinate text that goes inside ``<box>…</box>`` for ``box_format`` (see the module table).

    ``xyxy``: pixels on the original image of ``size = (width, height)``.
    """
    return get_family(box_format).format_box(xyxy, size, fed_size=fed_size, min_pixels=min_pixels,
                                             max_pixels=max_pixels)


def format_point(xy: Sequence[float], size: tuple[int, int], box_format: str, *,
                 fed_size: tuple[int, int] | None = None, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                 max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> str:
    """A point (e.g. a DriveLM c-tag centre) in the same coordinate convention as :func:`format_box`."""
    return get_family(box_format).format_point(xy, size, fed_size=fed_size, min_pixels=min_pixels,
                                               max_pixels=max_pixels)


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

#: The text inside ``<box>…</box>`` per format (whole-string match; spaces and decimals tolerated).
BOX_TEXT_RE: dict[str, re.Pattern] = {name: fam.box_pattern for name, fam in FAMILIES.items()}


def parse_box_text(text: str, box_format: str) -> tuple[float, float, float, float] | None:
    """The four numbers of a ``<box>`` text in ``box_format``'s own coordinates (0–1000, or resized pixels for
    ``qwen2.5-vl``); None when the text does not have the format's shape or the box is inverted (x2 < x1 or
    y2 < y1). A zero-width box is kept: :func:`format_box` writes one for an object under one output unit."""
    m = get_family(box_format).box_pattern.fullmatch(text)
    if m is None:
        return None
    x1, y1, x2, y2 = (float(v) for v in m.groups())
    return (x1, y1, x2, y2) if x2 >= x1 and y2 >= y1 else None


def unformat_box(coords: Sequence[float], size: tuple[int, int], box_format: str, *,
                 fed_size: tuple[int, int] | None = None, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                 max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> list[float]:
    """A box in ``box_format``'s coordinates -> pixel xyxy on the original image of ``size = (width,
    height)``; the inverse of the scaling :func:`format_box` applies (same ``fed_size``/pixel bounds)."""
    return get_family(box_format).unformat_box(coords, size, fed_size=fed_size, min_pixels=min_pixels,
                                               max_pixels=max_pixels)


def parse_box(text: str, size: tuple[int, int], box_format: str, *, fed_size: tuple[int, int] | None = None,
              min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
              max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> list[float] | None:
    """The inverse of :func:`format_box`: ``<box>`` text -> pixel xyxy on the original image of ``size``, or
    None for malformed text (:func:`parse_box_text`)."""
    coords = parse_box_text(text, box_format)
    if coords is None:
        return None
    return unformat_box(coords, size, box_format, fed_size=fed_size, min_pixels=min_pixels, max_pixels=max_pixels)
