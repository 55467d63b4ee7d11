"""The instruction data's assistant answer about a scene: the summary with ``<box>`` coordinates, the
per-object elaboration (semantic, spatial, motion, reasoning) and the multi-frame summary with kinematics.

The summary templates and the critical-object policy are the runtime's (``workbench.runtime.scene_text``,
``workbench.runtime.scene``), so the instruction data describe a scene exactly as the memory bank and the
runner do; what is here only the instruction data need.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass

from workbench.builders.boxes import QWEN_DEFAULT_MAX_PIXELS, QWEN_DEFAULT_MIN_PIXELS, format_box
from workbench.builders.object_reasoning import drivelm_facts, reasoning
from workbench.logs.schema import Frame
from workbench.runtime.scene import ObjectContext, object_distance
from workbench.runtime.scene_text import (
    LANE_TEXT,
    MOTION_TEXT,
    SPEEDLESS_MOTIONS,
    box_tag,
    ego_sentence,
    object_properties,
    render_ref,
    render_summary,
)
from workbench.runtime.vocabulary import TRAFFIC_ELEMENTS, category_group


@dataclass
class BoxStyle:
    """How ``<box>`` coordinates are rendered: ``box_format`` (see ``boxes.BOX_FORMATS``), the size of the
    image file each camera's image will be fed at (after a build-time resize; Qwen2.5-VL only) and the
    Qwen2.5-VL processor's min/max pixels. A ``scene_text.BoxRenderer``."""

    box_format: str = "qwen2-vl"
    fed_sizes: dict[str, tuple[int, int]] | None = None  # camera -> (width, height) of the written image
    min_pixels: int = QWEN_DEFAULT_MIN_PIXELS
    max_pixels: int = QWEN_DEFAULT_MAX_PIXELS

    def render(self, camera: str, xyxy: Sequence[float], size: tuple[int, int]) -> str:
        fed = (self.fed_sizes or {}).get(camera)
        return format_box(xyxy, size, self.box_format, fed_size=fed, min_pixels=self.min_pixels,
                          max_pixels=self.max_pixels)


def _object_line(i: int, c: ObjectContext, frame: Frame, rng: random.Random, box_style: BoxStyle | None) -> str:
    # The source's own look of the object (DriveLM "white sedan") when it gives one.
    noun = f"{c.light_state} {c.noun}" if c.light_state else (c.appearance or c.noun)
    sem = f"{noun} ({category_group(c.obj.category)})"
    box = box_tag(c, box_style)
    box = f"{box} " if box else ""
    where = f"in {c.camera}, " if c.camera else ""
    is_control = c.obj.category in TRAFFIC_ELEMENTS
    # Without a 3-D position (DriveLM alone) the lane is unknown: say nothing rather than guess.
    lane_known = c.x_m is not None or c.obj.lane_relation is not None
    spatial = f"{box}{where}" + ("" if is_control or not lane_known else f"{LANE_TEXT.get(c.lane, 'outside the ego lane')}, ")
    spatial += f"{c.distance_m:.1f} m {c.side}" if c.distance_m is not None else c.side
    motion = "static traffic element" if is_control else rng.choice(MOTION_TEXT[c.motion])
    if not is_control and c.motion not in SPEEDLESS_MOTIONS:
        motion += f" at {c.speed_mps:.1f} m/s"
    if not is_control and c.x_m is None:  # no 3-D track (DriveLM): the source's moving status, if any
        status = drivelm_facts(frame, c.obj.track_id).get("status")
        if status and status not in motion:
            motion += f" ({status})"
    return f"Object {i}: semantic: {sem}; spatial: {spatial}; motion: {motion}; reasoning: {reasoning(c, frame, rng)}"


def render_elaboration(frame: Frame, contexts: Sequence[ObjectContext], rng: random.Random,
                       box_style: BoxStyle | None = None) -> str:
    """Per critical object: semantic, spatial, motion attributes and behavioural reasoning."""
    if not contexts:
        return rng.choice(["No object requires a reaction.", "Ego can keep its plan; nothing critical is present."])
    return "\n".join(_object_line(i, c, frame, rng, box_style) for i, c in enumerate(contexts, 1))


def render_answer(frame: Frame, contexts: Sequence[ObjectContext], rng: random.Random,
                  box_style: BoxStyle | None = None, elaborate: bool = True) -> str:
    """``Summary: …`` (+ ``\\nElaboration:\\n…``) — the multi-view assistant answer."""
    out = "Summary: " + render_summary(frame, contexts, rng, box_style)
    if elaborate:
        out += "\nElaboration:\n" + render_elaboration(frame, contexts, rng, box_style)
    return out


def split_answer(text: str) -> tuple[str, str]:
    """(summary, elaboration) of a :func:`render_answer` text (elaboration ``""`` when absent)."""
    body = text.removeprefix("Summary: ")
    summary, _, elab = body.partition("\nElaboration:\n")
    return summary, elab


# ----------------------------------------------------------------------------------------------- multi-frame

def track_kinematics(frames: Sequence[Frame], track_id: str) -> dict:
    """Speed (m/s), acceleration (m/s²), trend and range trend of ``track_id`` over ``frames`` (oldest first).

    Speeds come from the objects' velocities; ``trend`` is ``accelerating`` / ``decelerating`` /
    ``constant`` (|a| < 0.3 m/s², over the window), ``range`` is ``approaching`` / ``receding`` / ``steady``
    (distance change under 0.25 m) between the last two frames the object is seen in: the trend *now*.
    """
    seen = [(f.timestamp_us / 1e6, o) for f in frames for o in f.objects if o.track_id == track_id]
    if not seen:
        return {}
    t_last, last = seen[-1]
    speed = math.hypot(*last.velocity)
    out = {"speed_mps": speed, "trend": "constant", "range": "steady", "accel_mps2": 0.0}
    if len(seen) >= 2:
        t0, first = seen[0]
        dt = t_last - t0
        if dt > 0:
            acc = (speed - math.hypot(*first.velocity)) / dt
            out["accel_mps2"] = acc
            out["trend"] = "constant" if abs(acc) < 0.3 else ("accelerating" if acc > 0 else "decelerating")
            # Range trend now: over the last step, so a car that has just passed ego reads "receding".
            d0, d1 = object_distance(seen[-2][1]), object_distance(last)
            if d0 is not None and d1 is not None and abs(d1 - d0) >= 0.25:
                out["range"] = "approaching" if d1 < d0 else "receding"
    return out


def render_multiframe_summary(frames: Sequence[Frame], contexts: Sequence[ObjectContext], rng: random.Random,
                              box_style: BoxStyle | None = None) -> str:
    """Summary over a short clip (oldest first, the last frame current): per critical object its velocity,
    motion trend, distance and box **in the last frame**. ``contexts`` come from the last frame."""
    frame = frames[-1]
    head = ego_sentence(frame, rng)
    if not contexts:
        return head + " " + rng.choice(["No critical objects in the clip.", "Nothing critical over the last frames."])
    items = []
    for i, c in enumerate(contexts, 1):
        k = track_kinematics(frames, c.obj.track_id)
        c.extra.update(k)
        props = object_properties(c, rng)
        kin = f"{k.get('speed_mps', c.speed_mps):.1f} m/s, {k.get('trend', 'constant')}, {k.get('range', 'steady')}"
        dist = f", {c.distance_m:.1f} m away" if c.distance_m is not None else ""
        items.append(f"{i}. {render_ref(c, box_style, properties=props)} ({kin}{dist})")
    lead = rng.choice(["Critical objects in the current frame:", "In the last frame the critical objects are:"])
    return f"{head} {lead} " + "; ".join(items) + "."
