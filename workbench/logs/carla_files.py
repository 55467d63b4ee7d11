"""Route discovery and file loading for the CARLA reader (:mod:`workbench.logs.carla`): folder names,
route folders under a root, per-folder frame listings, JSON-or-literal files and their number fields,
image headers."""

from __future__ import annotations

import ast
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from workbench.errors import LogError

MEASUREMENTS_DIR = "measurements"
BOX_DIRS = ("boxes", "3d_bbs", "label_raw")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
MAX_DEPTH = 4


def _frame_files(folder: Path, exts: tuple[str, ...]) -> dict[int, str]:
    """Frame number -> file name for the files in ``folder`` whose stem is an integer (one listing)."""
    out: dict[int, str] = {}
    try:
        it = os.scandir(folder)
    except FileNotFoundError:
        return out
    with it:
        for entry in it:
            stem, ext = os.path.splitext(entry.name)
            if ext.lower() in exts and stem.isdigit():
                out[int(stem)] = entry.name
    return out


def _is_route_dir(path: Path) -> bool:
    return (path / MEASUREMENTS_DIR).is_dir()


def find_route_dirs(root: Path) -> list[Path]:
    """Route folders (holding ``measurements/``) under ``root``, sorted; ``[root]`` if root is one."""
    if _is_route_dir(root):
        return [root]
    found: list[Path] = []

    def walk(d: Path, depth: int) -> None:
        if depth > MAX_DEPTH:
            return
        try:
            entries = sorted(e.name for e in os.scandir(d) if e.is_dir() and not e.name.startswith("."))
        except (FileNotFoundError, NotADirectoryError, PermissionError):
            return
        for name in entries:
            sub = d / name
            if _is_route_dir(sub):
                found.append(sub)
            else:
                walk(sub, depth + 1)

    walk(root, 1)
    return sorted(found)


def _load_json_or_literal(path: Path, record: int | None = None) -> Any:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise LogError(f"cannot read: {e}", file=str(path), record=record) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        try:  # TransFuser 2021 writes str(dict) into measurements/*.json
            return ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise LogError(f"malformed JSON: {e.msg} (line {e.lineno})", file=str(path), record=record) from None


def _finite(d: dict, key: str, path: Path, frame_no: int) -> float:
    if key not in d:
        raise LogError("missing field", file=str(path), record=frame_no, field=key)
    v = d[key]
    if isinstance(v, bool):
        v = float(v)
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise LogError(f"expected a number, got {d[key]!r}", file=str(path), record=frame_no, field=key) from None
    if not math.isfinite(v):
        raise LogError(f"non-finite value {v}", file=str(path), record=frame_no, field=key)
    return v


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:  # lazy: reads the header only
        return int(im.size[0]), int(im.size[1])


@dataclass
class _Route:
    path: Path
    episode_id: str
    measurements: dict[int, str]
    cameras: dict[str, dict[int, str]]  # folder name -> frame -> file
    boxes_dir: str | None
    boxes: dict[int, str]
