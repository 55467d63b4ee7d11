"""DriveLM field helpers (no reader state): nuScenes image file names, the map of a log, category
refinement from the visual description, ``Status`` attributes, the ``2d_bbox`` clip, and the image and
file peeks (image size from the header, "is this a DriveLM JSON")."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any

from workbench.logs.categories import lookup
from workbench.logs.schema import Camera

_FILE_RE = re.compile(r"^(?P<log>.+?)__(?P<cam>[A-Z_]+)__(?P<utime>\d+)\.[A-Za-z]+$")
_PEEK_BYTES = 4096


def parse_image_name(path: str) -> tuple[str, str, int] | None:
    """``(log, camera, utime_us)`` from a nuScenes file name ``<log>__<CAM>__<utime>.jpg``, else None."""
    m = _FILE_RE.match(os.path.basename(path))
    return (m.group("log"), m.group("cam"), int(m.group("utime"))) if m else None


def map_name_from_log(log: str) -> str:
    """nuScenes map of a log when its name prefix decides it (n008 = Boston); ``""`` otherwise."""
    return "boston-seaport" if log.startswith("n008-") else ""


def refine_category(category: str, description: str) -> str | None:
    """Workbench category for a DriveLM ``Category`` (+ visual description for "Traffic element")."""
    cat = lookup("drivelm", category)
    if cat is None:  # DriveLM spelling varies ("Traffic Element", "vehicle")
        table = {k.lower(): k for k in ("Vehicle", "Pedestrian", "Traffic element", "Traffic light", "Cyclist",
                                         "Bicycle", "Motorcycle", "Truck", "Bus", "Traffic cone", "Barrier",
                                         "Animal", "Other")}
        key = table.get(category.strip().lower())
        cat = lookup("drivelm", key) if key else None
    if category.strip().lower() == "traffic element":
        d = description.lower()
        if "light" in d or "signal" in d:
            return "traffic_light"
        if "stop sign" in d:
            return "stop_sign"
        if "cone" in d:
            return "traffic_cone"
        if "barrier" in d or "barricade" in d or "bollard" in d:
            return "barrier"
        return "traffic_sign"
    if cat == "car":  # DriveLM calls every vehicle "Vehicle"; its description often names the kind
        d = description.lower()
        for words, refined in ((("truck", "lorry"), "truck"), (("bus",), "bus"), (("motorcycle", "motorbike",
                               "scooter"), "motorcycle"), (("bicycle", "bike"), "bicycle")):
            if any(re.search(rf"\b{w}", d) for w in words):
                return refined
    return cat


_GROUPS = {"car": "vehicle", "truck": "vehicle", "bus": "vehicle", "trailer": "vehicle",
           "construction_vehicle": "vehicle", "emergency_vehicle": "vehicle", "motorcycle": "cycle",
           "bicycle": "cycle", "pedestrian": "pedestrian"}
_STATES = {"moving": "moving", "stationary": "stopped", "stopped": "stopped", "parked": "parked",
           "standing": "standing", "still": "stopped"}


def status_attributes(category: str, status: Any, description: str) -> list[str]:
    """nuScenes-style attributes from a DriveLM Status (and a traffic light's colour)."""
    out: list[str] = []
    if isinstance(status, str) and status.strip():
        group = _GROUPS.get(category, category)
        state = _STATES.get(status.strip().lower(), status.strip().lower().replace(" ", "_"))
        if group == "pedestrian" and state == "stopped":
            state = "standing"
        out.append(f"{group}.{state}")
    if category == "traffic_light":
        for colour in ("red", "yellow", "green"):
            if colour in description.lower():
                out.append(f"traffic_light.{colour}")
                break
    return out


def clip_box(bbox: Any, cam: Camera | None) -> tuple[float, float, float, float] | None:
    if not isinstance(bbox, (list, tuple)) or len(bbox) != 4:
        return None
    try:
        x1, y1, x2, y2 = (float(v) for v in bbox)
    except (TypeError, ValueError):
        return None
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        return None
    x1, x2 = min(x1, x2), max(x1, x2)
    y1, y2 = min(y1, y2), max(y1, y2)
    if cam is not None:
        x1, x2 = max(0.0, x1), min(float(cam.width), x2)
        y1, y2 = max(0.0, y1), min(float(cam.height), y2)
    if x2 <= x1 or y2 <= y1:
        return None
    return (x1, y1, x2, y2)


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:  # lazy: header only
        return int(im.size[0]), int(im.size[1])


def _looks_like_drivelm(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(_PEEK_BYTES).decode("utf-8", "ignore")
    except OSError:
        return False
    return head.lstrip().startswith("{") and ('"key_frames"' in head or '"scene_description"' in head)
