"""DriveLM QA as instruction dialogues (``mode=drivelm_qa``), fully converted to the build's box format.

Per key frame, the QA pairs of ``qa_kinds`` become dialogues of ``qa_turns_per_sample`` turns; the first user
turn carries one ``<image>`` per view of the sample (``CAMERA: <image>``), in order. Conversion of a turn:

* **c-tags** ``<c1,CAM_BACK,420.0,540.0>`` in the question **and** the answer become
  ``<ref>In CAM_BACK, the white sedan</ref><box>…</box>``: DriveLM's own appearance text
  (``Visual_description``) and the key object's ``2d_bbox`` in that camera, rendered per ``box_format`` for
  the written image of that camera; never the tag id. Questions that ask for the appearance or the kind of
  the object itself (:data:`NEUTRAL_QUESTION`) name it ``the object`` instead, so the question does not
  give its answer away.
* DriveLM's traffic-element lists ``(c, s, x1, y1, x2, y2)`` (original CAM_FRONT pixels) become refs with
  boxes too, and the question asks for them in that form.
* A turn is **dropped and counted** when its text refers to a camera whose image the sample does not carry
  (``qa_dropped_camera_missing``), when a question about a direction around ego (``to the back of the ego
  car``, ``behind the ego car`` …) has no view of that direction (``qa_dropped_unanswerable``), or when a
  c-tag names no key object with a box in its camera (``qa_dropped_unboxed_tag``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

from workbench.agent.vocabulary import TRAFFIC_ELEMENTS, category_noun
from workbench.builders.instruct_rows import IMAGE_TOKEN, object_row
from workbench.logs.ctags import CTAG_RE, parse_ctag
from workbench.logs.schema import Frame

#: Questions about the tagged object's own look or kind: the ref must not carry its appearance.
NEUTRAL_QUESTION = re.compile(r"visual description of|what kind of|what does .* mean|a traffic sign or a road "
                              r"barrier|traffic signs\?|what is the category", re.I)
_DIRECTION = re.compile(r"\b(front|back)(?: (left|right))? of the ego\b|\b(behind|in front of) the ego\b", re.I)
_ELEMENT_LIST_Q = re.compile(r"predict the bounding box", re.I)
_ELEMENT = re.compile(r"\(\s*([A-Za-z][A-Za-z ]*?)\s*,\s*([A-Za-z][A-Za-z ]*?)\s*,\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*,"
                      r"\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*\)")
ELEMENT_QUESTION = ("Identify all the traffic elements in the front view, categorize them and determine their "
                    "status; give each one as a ref with its box.")
_ELEMENT_CATEGORIES = {"traffic light": "traffic_light", "traffic sign": "traffic_sign", "stop sign": "stop_sign"}


def needed_views(text: str) -> list[set[str]]:
    """For each direction around ego the text asks about, the cameras that show it (one must be present)."""
    out = []
    for m in _DIRECTION.finditer(text):
        if m.group(3):  # behind / in front of the ego
            side = "BACK" if m.group(3).lower() == "behind" else "FRONT"
            out.append({f"CAM_{side}", f"CAM_{side}_LEFT", f"CAM_{side}_RIGHT"})
        else:
            cam = f"CAM_{m.group(1).upper()}" + (f"_{m.group(2).upper()}" if m.group(2) else "")
            out.append({cam})
    return out


class TurnDropped(Exception):
    def __init__(self, counter: str):
        super().__init__(counter)
        self.counter = counter


class _Renderer:
    """Renders the c-tags of one frame's texts and collects the referred objects (one entry per object)."""

    def __init__(self, frame: Frame, views: Sequence[str], style: Any):
        self.frame, self.views, self.style = frame, list(views), style
        self.by_id = {o.track_id: o for o in frame.objects}
        self.infos = frame.extras.get("drivelm_objects") or {}
        self.objects: list[dict] = []  # referred by the turn being converted

    def _name(self, track_id: str, category: str | None) -> str:
        desc = str((self.infos.get(track_id) or {}).get("visual_description") or "").strip().rstrip(".").strip()
        noun = category_noun(category or "other")
        if not desc:
            return f"the {noun}"
        desc = desc[0].lower() + desc[1:]
        # "No entry." names a sign's message, not a thing: keep the category noun for traffic elements.
        if category in TRAFFIC_ELEMENTS and not any(w in desc.lower() for w in ("sign", "light", "signal")):
            desc = f"{desc} {noun}"
        return f"the {desc}"

    def _ref(self, camera: str, name: str, xyxy: Sequence[float], key: tuple, row: dict) -> str:
        cam = self.frame.cameras[camera]
        coords = self.style.render(camera, xyxy, (cam.width, cam.height))
        self.objects.append(row)
        return f"<ref>In {camera}, {name}</ref><box>{coords}</box>"

    def tags(self, text: str, neutral: bool = False) -> str:
        def sub(m: re.Match) -> str:
            tag = parse_ctag(m.group(0))
            if tag is None or tag.camera not in self.views:
                raise TurnDropped("qa_dropped_camera_missing")
            obj = self.by_id.get(tag.id)
            box = obj.boxes_2d.get(tag.camera) if obj is not None else None
            if box is None:
                raise TurnDropped("qa_dropped_unboxed_tag")
            cam = self.frame.cameras[tag.camera]
            row = object_row(obj, tag.camera, self.views.index(tag.camera), box.xyxy, (cam.width, cam.height))
            name = "the object" if neutral else self._name(tag.id, obj.category)
            return self._ref(tag.camera, name, box.xyxy, (tag.id, tag.camera), row)

        return CTAG_RE.sub(sub, text)

    def element_list(self, answer: str) -> str:
        """DriveLM's ``(c, s, x1, y1, x2, y2)`` traffic-element tuples (CAM_FRONT pixels) as refs with boxes."""
        if "CAM_FRONT" not in self.views:
            raise TurnDropped("qa_dropped_unanswerable")
        cam = self.frame.cameras["CAM_FRONT"]
        refs = []
        for k, m in enumerate(_ELEMENT.finditer(answer), 1):
            kind, state = m.group(1).strip().lower(), m.group(2).strip().lower()
            x1, y1, x2, y2 = (float(v) for v in m.group(3, 4, 5, 6))
            x1, y1, x2, y2 = max(0.0, x1), max(0.0, y1), min(float(cam.width), x2), min(float(cam.height), y2)
            if x2 <= x1 or y2 <= y1:
                continue
            name = f"a {kind}" + (f" ({state})" if state and state != "unknown" else " (state not visible)")
            row = object_row(None, "CAM_FRONT", self.views.index("CAM_FRONT"), (x1, y1, x2, y2),
                             (cam.width, cam.height), track_id=f"element{k}",
                             category=_ELEMENT_CATEGORIES.get(kind, "other"))
            refs.append(self._ref("CAM_FRONT", name, (x1, y1, x2, y2), ("element", k), row))
        if not refs:
            raise TurnDropped("qa_dropped_unboxed_tag")
        return f"There are {len(refs)} traffic elements in the front view: " + ", ".join(refs) + "."


def convert_turn(q: Any, r: _Renderer) -> tuple[str, str, list[dict]]:
    """(question, answer, referred objects) of one DriveLM QA pair; raises :class:`TurnDropped` (module
    docstring)."""
    r.objects = []
    for need in needed_views(q.question) + needed_views(q.answer):
        if not need & set(r.views):
            raise TurnDropped("qa_dropped_unanswerable")
    if _ELEMENT_LIST_Q.search(q.question):
        return ELEMENT_QUESTION, r.element_list(q.answer), r.objects
    question = r.tags(q.question, neutral=bool(NEUTRAL_QUESTION.search(q.question)))
    return question, r.tags(q.answer), r.objects


def drivelm_dialogues(frame: Frame, views: Sequence[str], style: Any, sample_id: str, qa_kinds: Sequence[str],
                      turns_per_sample: int) -> tuple[list[tuple[str, list[dict], list[dict]]], dict[str, int]]:
    """(dialogues as ``(id, turns, referred objects)``, counters) of one frame (module docstring)."""
    counters: dict[str, int] = {}
    kept: list[tuple[str, str, list[dict]]] = []
    renderer = _Renderer(frame, views, style)
    for q in (q for q in frame.qa if q.kind in qa_kinds):
        try:
            kept.append(convert_turn(q, renderer))
            counters["qa_turns"] = counters.get("qa_turns", 0) + 1
        except TurnDropped as e:
            counters[e.counter] = counters.get(e.counter, 0) + 1
    step = turns_per_sample or max(1, len(kept))
    prefix = "".join(f"{c}: {IMAGE_TOKEN}\n" for c in views)
    out = []
    for k in range(0, len(kept), step):
        turns: list[dict] = []
        objects: dict[tuple, dict] = {}  # one entry per (object, camera), first mention first
        for i, (question, answer, objs) in enumerate(kept[k:k + step]):
            turns += [{"role": "user", "content": (prefix if i == 0 else "") + question},
                      {"role": "assistant", "content": answer}]
            for o in objs:
                objects.setdefault((o["track_id"], o["camera"]), o)
        out.append((f"{sample_id}/qa{k // step:03d}", turns, list(objects.values())))
    return out, counters
