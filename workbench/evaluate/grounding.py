"""Grounded objects of a VLM answer and their precision / recall / F1 against a reference answer.

**Parsing** (:func:`parse_answer`). Every ``<ref>In CAMERA, properties</ref><box>coords</box>`` of an answer is
one grounded object: the camera comes from the ref text (``In CAM_FRONT, …``), the coordinates are read back
with :func:`workbench.builders.boxes.parse_box` in the dataset's ``box_format`` to pixels on the **original**
image of that camera (:class:`SampleGeometry`: multi-view and DriveLM rows name their views ``CAM: <image>``
in the user turn; a multi-frame row's boxes are all on its last, current frame). The same object named twice
with the same box (the multi-frame summary and elaboration both do) is one object. A bare ``<box>`` with no
ref before it (the multi-view elaboration repeats the summary's boxes that way) is checked for its shape but
is no object. *Malformed* (:attr:`ParsedAnswer.malformed`): a ``<box>`` whose text does not have the format's
shape or is inverted, a ref + box whose ref names no camera, or unbalanced ``<ref>``/``<box>`` tags. A camera
the sample has no image of is a wrong prediction (it matches nothing), not a malformed one.

**Matching** (:func:`match`). Within one (camera, image), predicted and reference objects are paired
one-to-one by the Hungarian algorithm (``scipy.optimize.linear_sum_assignment``) on IoU, only pairs with
IoU >= ``iou_threshold`` (0.5) allowed: the weight ``K + IoU`` (K larger than any number of pairs) makes the
assignment first maximise the number of pairs, then their total IoU, so no greedy choice of one high-IoU pair
can cost two matches. Precision = matched / predicted, recall = matched / reference objects, F1 their
harmonic mean, micro-averaged over objects (per camera and overall); 0 when the denominator is 0.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from workbench.builders.boxes import (
    QWEN_DEFAULT_MAX_PIXELS,
    QWEN_DEFAULT_MIN_PIXELS,
    REF_BOX_RE,
    parse_box,
    parse_box_text,
)

BOX_RE = re.compile(r"<box>((?:(?!</?box>).)*?)</box>", re.S)
REF_CAMERA_RE = re.compile(r"\s*In\s+([A-Za-z][A-Za-z0-9_]*)\s*,")
VIEW_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*): <image>", re.M)
UNKNOWN_CAMERA = "unknown"  # per-camera key of refs that name no camera (malformed)


@dataclass(frozen=True)
class GroundedObject:
    camera: str  # as the ref names it (UNKNOWN_CAMERA when it names none)
    image_index: int | None  # into the row's images; None for a camera the sample has no image of
    xyxy: tuple[float, float, float, float]  # px on the original image (None-camera: the format's own numbers)
    ref: str = ""  # the ref text


@dataclass
class ParsedAnswer:
    objects: list[GroundedObject] = field(default_factory=list)
    malformed: int = 0  # malformed box texts / refs without a camera / unbalanced tags
    boxes: int = 0  # <box>…</box> spans seen, with or without a ref


@dataclass(frozen=True)
class SampleGeometry:
    """Where each camera's boxes live in a row: image index, original size and the size of the image file
    the processor is fed (``image_sizes``), plus the build's box format and Qwen2.5-VL pixel bounds."""

    box_format: str
    views: dict[str, int]  # camera -> image index
    source_sizes: tuple[tuple[int, int], ...]
    fed_sizes: tuple[tuple[int, int], ...]
    current_frame_only: bool = False  # multi_frame: every box is on the last image
    min_pixels: int = QWEN_DEFAULT_MIN_PIXELS
    max_pixels: int = QWEN_DEFAULT_MAX_PIXELS

    @classmethod
    def of_row(cls, row: dict, box_format: str, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
               max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> SampleGeometry:
        first_user = next((m["content"] for m in row["messages"] if m["role"] == "user"), "")
        views = {c: i for i, c in enumerate(VIEW_RE.findall(first_user))}
        for o in row.get("referred_objects", []):  # multi-frame prompts say "Frame k:", not the camera
            views.setdefault(o["camera"], o["image_index"])
        return cls(box_format, views, tuple(tuple(s) for s in row["source_image_sizes"]),
                   tuple(tuple(s) for s in row["image_sizes"]), row.get("mode") == "multi_frame",
                   min_pixels, max_pixels)

    def image_of(self, camera: str) -> int | None:
        if self.current_frame_only:
            return len(self.fed_sizes) - 1  # a clip is one camera; a wrong name still matches nothing
        return self.views.get(camera)


def parse_answer(text: str, geo: SampleGeometry) -> ParsedAnswer:
    """The grounded objects of ``text`` and its malformed-box count (module docstring)."""
    out = ParsedAnswer()
    n_open, n_close = text.count("<box>"), text.count("</box>")
    out.malformed += abs(n_open - n_close) + abs(text.count("<ref>") - text.count("</ref>"))
    spans = BOX_RE.findall(text)
    out.boxes = len(spans)
    out.malformed += sum(parse_box_text(s, geo.box_format) is None for s in spans)
    seen: set[tuple] = set()
    for m in REF_BOX_RE.finditer(text):
        ref, box_text = m.group(1), m.group(2)
        cam_m = REF_CAMERA_RE.match(ref)
        coords = parse_box_text(box_text, geo.box_format)
        if coords is None:
            continue  # counted above
        if cam_m is None:
            out.malformed += 1
            obj = GroundedObject(UNKNOWN_CAMERA, None, coords, ref)
        else:
            cam = cam_m.group(1)
            idx = geo.image_of(cam)
            xyxy = coords if idx is None else tuple(parse_box(
                box_text, geo.source_sizes[idx], geo.box_format, fed_size=geo.fed_sizes[idx],
                min_pixels=geo.min_pixels, max_pixels=geo.max_pixels))
            obj = GroundedObject(cam, idx, xyxy, ref)
        key = (obj.camera, obj.image_index, box_text.strip())
        if key not in seen:
            seen.add(key)
            out.objects.append(obj)
    return out


def iou_matrix(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> np.ndarray:
    """IoU [len(a), len(b)] of pixel xyxy boxes (two identical zero-area boxes: 1)."""
    if not len(a) or not len(b):
        return np.zeros((len(a), len(b)))
    p, q = np.asarray(a, float)[:, None, :], np.asarray(b, float)[None, :, :]
    iw = np.clip(np.minimum(p[..., 2], q[..., 2]) - np.maximum(p[..., 0], q[..., 0]), 0, None)
    ih = np.clip(np.minimum(p[..., 3], q[..., 3]) - np.maximum(p[..., 1], q[..., 1]), 0, None)
    inter = iw * ih
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    union = area(p) + area(q) - inter
    # Zero-area boxes (an object under one output unit) overlap only an identical box, at IoU 1.
    same = np.all(p == q, axis=-1)
    return np.where(union > 0, inter / np.where(union > 0, union, 1), same.astype(float))


def hungarian_pairs(iou: np.ndarray, threshold: float = 0.5) -> list[tuple[int, int, float]]:
    """One-to-one (row, col, IoU) pairs with IoU >= ``threshold``: the most pairs, then the largest total IoU."""
    from scipy.optimize import linear_sum_assignment

    if iou.size == 0:
        return []
    ok = iou >= threshold
    big = min(iou.shape) + 1.0
    rows, cols = linear_sum_assignment(np.where(ok, big + iou, 0.0), maximize=True)
    return [(int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols) if ok[r, c]]


def match(pred: Iterable[GroundedObject], ref: Iterable[GroundedObject],
          threshold: float = 0.5) -> dict[str, dict[str, float]]:
    """Per camera ``{"tp", "predicted", "reference", "iou_sum"}`` of one sample (module docstring)."""
    groups: dict[tuple, tuple[list, list]] = {}
    for side, objs in ((0, pred), (1, ref)):
        for o in objs:
            groups.setdefault((o.camera, o.image_index), ([], []))[side].append(o)
    out: dict[str, dict[str, float]] = {}
    for (cam, idx), (ps, rs) in groups.items():
        c = out.setdefault(cam, {"tp": 0, "predicted": 0, "reference": 0, "iou_sum": 0.0})
        c["predicted"] += len(ps)
        c["reference"] += len(rs)
        if idx is None or cam == UNKNOWN_CAMERA:
            continue
        pairs = hungarian_pairs(iou_matrix([p.xyxy for p in ps], [r.xyxy for r in rs]), threshold)
        c["tp"] += len(pairs)
        c["iou_sum"] += sum(v for _, _, v in pairs)
    return out


def prf(tp: float, predicted: float, reference: float) -> dict[str, float]:
    """Precision, recall, F1 (0 where a denominator is 0)."""
    p = tp / predicted if predicted else 0.0
    r = tp / reference if reference else 0.0
    return {"precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r else 0.0}


def summarise(per_sample: Iterable[dict[str, dict[str, float]]]) -> dict:
    """Micro-averaged P/R/F1 overall and per camera, with the counts, from :func:`match` outputs."""
    cams: dict[str, dict[str, float]] = {}
    for m in per_sample:
        for cam, c in m.items():
            acc = cams.setdefault(cam, {"tp": 0, "predicted": 0, "reference": 0, "iou_sum": 0.0})
            for k in acc:
                acc[k] += c[k]
    total = {k: sum(c[k] for c in cams.values()) for k in ("tp", "predicted", "reference", "iou_sum")}

    def block(c: dict) -> dict:
        return {**prf(c["tp"], c["predicted"], c["reference"]), "matched": int(c["tp"]),
                "predicted": int(c["predicted"]), "reference": int(c["reference"]),
                "mean_iou_matched": c["iou_sum"] / c["tp"] if c["tp"] else None}

    return {"overall": block(total), "per_camera": {cam: block(c) for cam, c in sorted(cams.items())}}
