"""The DriveLM c-tag grammar: ``<c1,CAM_FRONT,714.3,503.6>`` names an object in a DriveLM answer. One
definition, shared by the DriveLM reader and the builders."""

from __future__ import annotations

import re
from dataclasses import dataclass

#: A DriveLM object tag ``<c1,CAM_FRONT,714.3,503.6>``: id, camera, then any number of comma-separated
#: coordinate slots (none, empty or malformed ones included, so a reader can report them). Groups: id,
#: camera, the coordinate slots with their leading commas.
CTAG_RE = re.compile(r"<\s*(c\d+)\s*,\s*([A-Za-z_]+)\s*((?:,[^,<>]*)*)>")


@dataclass
class CTag:
    """A parsed c-tag: id, camera, pixel point (None when unusable)."""

    id: str
    camera: str
    point: tuple[float, float] | None
    raw: str
    num_coords: int  # how many coordinate slots the tag carried (2 when well formed; -1: one is not a number)


def parse_ctag(text: str) -> CTag | None:
    """Parse one c-tag; None when ``text`` is not a c-tag at all. Odd coordinate counts are kept
    (``num_coords`` says how many slots there were, empty ones included; ``point`` = the first two numbers
    when there are ≥ 2); ``num_coords`` is -1 when a coordinate is not a number."""
    m = CTAG_RE.fullmatch(text.strip())
    if not m:
        return None
    parts = [p.strip() for p in m.group(3).split(",")[1:]]
    coords: list[float] = []
    for part in parts:
        if not part:  # "<c3,CAM_FRONT,1142.5,537.5,>": an empty slot, counted but not kept
            continue
        try:
            coords.append(float(part))
        except ValueError:
            return CTag(m.group(1), m.group(2), None, text, -1)
    point = (coords[0], coords[1]) if len(coords) >= 2 else None
    return CTag(m.group(1), m.group(2), point, text, len(parts))


def find_ctags(text: str) -> list[str]:
    """Every c-tag substring in a text, in order (the text itself is never changed)."""
    return [m.group(0) for m in CTAG_RE.finditer(text)]


def ctag_ids(text: str) -> list[str]:
    """The ids (``c1``, …) of every c-tag in a text, in order."""
    return [m.group(1) for m in CTAG_RE.finditer(text)]
