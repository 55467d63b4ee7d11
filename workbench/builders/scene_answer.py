"""The instruction data's assistant answer about a scene, as the paper's VLM is trained on it.

* **Multi-view** (:func:`render_answer`): ``Summary:`` ego state (speed, manoeuvre, how it changes), the scene
  layout when the source names it, what is in view, and every critical object as a ref with its box; then
  ``Elaboration:`` each critical object in turn: semantic (category, the source's appearance), spatial (box,
  camera, lane, distance, bearing), motion (class, speed; crashed / stopped when the source says so) and the
  behavioural reasoning (:mod:`workbench.builders.object_reasoning`).
* **Multi-frame** (:func:`render_multiframe_answer`): over a clip (oldest first, the last frame current), the
  summary names ego's speed change and each critical object with its trend; the elaboration gives per object
  its velocity now, the trend (``crashed``, ``stopped``, ``stopping``, ``crossing``, ``approaching``,
  ``receding``, ``keeping its distance``; :func:`track_kinematics`), the distance now and its change over the
  clip, and the box in the last frame.

The ref templates and the critical-object policy are the agent layer's (``workbench.agent.scene_text``,
``workbench.agent.scene``), so the instruction data describe a scene as the memory bank and the runner do;
the wording is varied with the seeded ``random.Random`` of each sample.
"""

from __future__ import annotations

import math
import random
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from workbench.agent.scene import ObjectContext, object_distance
from workbench.agent.scene_text import (
    LANE_TEXT,
    MOTION_TEXT,
    SPEEDLESS_MOTIONS,
    box_tag,
    ego_known,
    ego_motion_sentence,
    ego_sentence,
    join_sentences,
    layout_sentence,
    object_properties,
    render_ref,
)
from workbench.agent.vocabulary import OBSTACLES, TRAFFIC_ELEMENTS, category_group
from workbench.builders.boxes import QWEN_DEFAULT_MAX_PIXELS, QWEN_DEFAULT_MIN_PIXELS, format_box
from workbench.builders.object_reasoning import drivelm_facts, reasoning
from workbench.logs.schema import Frame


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


@dataclass(frozen=True)
class Layout:
    """What a source says about the scene as a whole (native simulator logs: scenario and lane count)."""

    name: str | None = None  # a key of scene_text.LAYOUT_TEXT
    lanes: int | None = None


_GROUP_PLURAL = {"vehicle": "vehicles", "pedestrian": "pedestrians", "cyclist": "cyclists", "animal": "animals",
                 "traffic light": "traffic lights", "stop sign": "stop signs", "traffic sign": "traffic signs",
                 "obstacle": "obstacles", "other": "other objects"}


def census_sentence(frame: Frame, cameras: Sequence[str], rng: random.Random) -> str:
    """``In view: 7 vehicles, 2 pedestrians and 1 traffic light.`` over the objects with a 2-D box in one of
    ``cameras``; ``""`` when none."""
    if not any(o.box is not None for o in frame.objects):
        return ""  # key objects only (DriveLM alone): a count of them is not what is in view
    groups = Counter(category_group(o.category) for o in frame.objects if any(c in o.boxes_2d for c in cameras))
    if not groups:
        return ""
    parts = [f"{n} {g if n == 1 else _GROUP_PLURAL.get(g, g + 's')}" for g, n in
             sorted(groups.items(), key=lambda kv: (-kv[1], kv[0]))]
    listed = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
    return rng.choice([f"In view: {listed}.", f"The views show {listed}.", f"Visible: {listed}."])


def _noun(c: ObjectContext) -> str:
    noun = f"{c.light_state} {c.noun}" if c.light_state else (c.appearance or c.noun)
    return f"crashed {noun}" if c.status == "crashed" else noun


def _motion_text(c: ObjectContext, frame: Frame, rng: random.Random) -> str:
    if c.obj.category in TRAFFIC_ELEMENTS:
        return "static traffic element"
    if c.status == "crashed":
        return rng.choice(["crashed, not moving", "wrecked after a collision, standing"])
    if c.status == "stopped" and c.motion == "stationary":
        return rng.choice(["stopped in traffic", "stopped, waiting"])
    motion = rng.choice(MOTION_TEXT[c.motion])
    if c.motion not in SPEEDLESS_MOTIONS:
        motion += f" at {c.speed_mps:.1f} m/s"
    if c.x_m is None:  # no 3-D track (DriveLM): the source's moving status, if any
        status = drivelm_facts(frame, c.obj.track_id).get("status")
        if status and status not in motion:
            motion += f" ({status})"
    return motion


def _object_line(i: int, c: ObjectContext, frame: Frame, rng: random.Random, box_style: BoxStyle | None) -> str:
    sem = f"{_noun(c)} ({category_group(c.obj.category)})"
    box = box_tag(c, box_style)
    box = f"{box} " if box else ""
    where = f"in {c.camera}, " if c.camera else ""
    # Without a 3-D position (DriveLM alone) the lane is unknown: say nothing rather than guess.
    lane_known = c.x_m is not None or c.obj.lane_relation is not None
    spatial = f"{box}{where}" + ("" if c.obj.category in TRAFFIC_ELEMENTS or not lane_known
                                 else f"{LANE_TEXT.get(c.lane, 'outside the ego lane')}, ")
    spatial += f"{c.distance_m:.1f} m {c.side}" if c.distance_m is not None else c.side
    return (f"Object {i}: semantic: {sem}; spatial: {spatial}; motion: {_motion_text(c, frame, rng)}; "
            f"reasoning: {reasoning(c, frame, rng)}")


def render_elaboration(frame: Frame, contexts: Sequence[ObjectContext], rng: random.Random,
                       box_style: BoxStyle | None = None) -> str:
    """Per critical object: semantic, spatial, motion attributes and behavioural reasoning."""
    if not contexts:
        return rng.choice(["No object requires a reaction.", "Ego can keep its plan; nothing critical is present.",
                           "Nothing here calls for a change of plan."])
    return "\n".join(_object_line(i, c, frame, rng, box_style) for i, c in enumerate(contexts, 1))


_EMPTY = ["No critical objects are in view.", "There are no critical objects; the way ahead is clear.",
          "Nothing critical is in view.", "No object needs ego's attention right now."]
_LEADS = ["Critical objects:", "The critical objects are:", "Objects that matter:", "Ego has to watch:",
          "What matters for the next decision:"]


def render_summary_text(frame: Frame, contexts: Sequence[ObjectContext], rng: random.Random,
                        box_style: BoxStyle | None = None, *, cameras: Sequence[str] = (),
                        layout: Layout | None = None) -> str:
    """The multi-view summary (module docstring); the ego state is left out when the source has none."""
    head = join_sentences(ego_sentence(frame, rng), ego_motion_sentence(frame, rng),
                          layout_sentence(layout.name, layout.lanes, rng) if layout else "",
                          census_sentence(frame, cameras, rng) if cameras else "")
    if not contexts:
        return join_sentences(head, rng.choice(_EMPTY))
    items = [f"{i}. {render_ref(c, box_style, rng=rng)}" for i, c in enumerate(contexts, 1)]
    return join_sentences(head, f"{rng.choice(_LEADS)} " + "; ".join(items) + ".")


def render_answer(frame: Frame, contexts: Sequence[ObjectContext], rng: random.Random,
                  box_style: BoxStyle | None = None, elaborate: bool = True, *, cameras: Sequence[str] = (),
                  layout: Layout | None = None) -> str:
    """``Summary: …`` (+ ``\\nElaboration:\\n…``) — the multi-view assistant answer."""
    out = "Summary: " + render_summary_text(frame, contexts, rng, box_style, cameras=cameras, layout=layout)
    if elaborate:
        out += "\nElaboration:\n" + render_elaboration(frame, contexts, rng, box_style)
    return out


def split_answer(text: str) -> tuple[str, str]:
    """(summary, elaboration) of a :func:`render_answer` text (elaboration ``""`` when absent)."""
    body = text.removeprefix("Summary: ")
    summary, _, elab = body.partition("\nElaboration:\n")
    return summary, elab


# ----------------------------------------------------------------------------------------------- multi-frame

STEADY_RANGE_M = 0.25  # distance change over the last step below this: "steady"
CLIP_RANGE_M = 1.0  # distance change over the clip below this: "keeping its distance"


def _trend_class(seen: list, k: dict, last_obj) -> str:
    """The paper's per-object trend over the clip (module docstring), most telling first."""
    tails = {a.rsplit(".", 1)[-1].lower() for a in last_obj.attributes}
    v0 = math.hypot(*seen[0][1].velocity)
    if last_obj.category in TRAFFIC_ELEMENTS + OBSTACLES:
        return "static"
    if "crashed" in tails:
        return "crashed"
    if k["speed_mps"] < 0.5 and v0 < 0.5:
        return "stopped"
    if k["speed_mps"] < 1.0 and v0 - k["speed_mps"] >= 1.0:
        return "stopping"
    vx, vy = last_obj.velocity
    if math.hypot(vx, vy) >= 0.5 and abs(vy) > abs(vx):
        return "crossing"
    change = k.get("distance_change_m")
    if change is not None and abs(change) >= CLIP_RANGE_M:
        return "approaching" if change < 0 else "receding"
    return "keeping its distance"


def track_kinematics(frames: Sequence[Frame], track_id: str) -> dict:
    """Kinematics of ``track_id`` over ``frames`` (oldest first): ``speed_mps`` now, ``accel_mps2`` over the
    window, ``trend`` (``accelerating`` / ``decelerating`` / ``constant``, |a| < 0.3 m/s²), ``range``
    (``approaching`` / ``receding`` / ``steady`` over the last step: the trend *now*), ``distance_m`` now,
    ``distance_change_m`` since the first frame it is seen in (negative: closer), ``window_s``, and
    ``trend_class`` (:func:`_trend_class`). ``{}`` when the object is not seen."""
    seen = [(f.timestamp_us / 1e6, o) for f in frames for o in f.objects if o.track_id == track_id]
    if not seen:
        return {}
    t_last, last = seen[-1]
    speed = math.hypot(*last.velocity)
    d_last = object_distance(last)
    out = {"speed_mps": speed, "trend": "constant", "range": "steady", "accel_mps2": 0.0, "distance_m": d_last,
           "distance_change_m": None, "window_s": 0.0}
    if len(seen) >= 2:
        t0, first = seen[0]
        dt = t_last - t0
        out["window_s"] = dt
        d_first = object_distance(first)
        if d_first is not None and d_last is not None:
            out["distance_change_m"] = d_last - d_first
        if dt > 0:
            acc = (speed - math.hypot(*first.velocity)) / dt
            out["accel_mps2"] = acc
            out["trend"] = "constant" if abs(acc) < 0.3 else ("accelerating" if acc > 0 else "decelerating")
            d0 = object_distance(seen[-2][1])
            if d0 is not None and d_last is not None and abs(d_last - d0) >= STEADY_RANGE_M:
                out["range"] = "approaching" if d_last < d0 else "receding"
    out["trend_class"] = _trend_class(seen, out, last)
    return out


def _ego_change(frames: Sequence[Frame], rng: random.Random) -> str:
    """Ego's speed over the clip (``""`` without an ego state)."""
    first, last = frames[0], frames[-1]
    if not ego_known(last):
        return ""
    if last.crashed:
        return rng.choice(["Ego has collided.", "Ego is in a collision."])
    dt = (last.timestamp_us - first.timestamp_us) / 1e6
    v0, v1 = first.ego.speed, last.ego.speed
    if abs(v1 - v0) < 0.5:
        return rng.choice([f"Over the last {dt:.1f} s ego kept about {v1:.1f} m/s.",
                           f"Ego held its speed ({v1:.1f} m/s) over the clip."])
    verb = "slowed" if v1 < v0 else "sped up"
    return rng.choice([f"Over the last {dt:.1f} s ego {verb} from {v0:.1f} to {v1:.1f} m/s.",
                       f"Ego {verb} from {v0:.1f} to {v1:.1f} m/s in {dt:.1f} s."])


def _distance_text(k: dict, c: ObjectContext) -> str:
    d = k.get("distance_m", c.distance_m)
    if d is None:
        return "distance unknown"
    change = k.get("distance_change_m")
    if change is None or abs(change) < 0.1:
        return f"{d:.1f} m now, unchanged"
    return f"{d:.1f} m now, {abs(change):.1f} m {'closer' if change < 0 else 'farther'} than {k['window_s']:.1f} s ago"


def _kin_line(i: int, c: ObjectContext, k: dict, frame: Frame, rng: random.Random, box_style: BoxStyle | None) -> str:
    trend = k.get("trend_class", "keeping its distance")
    vel = "none (static)" if trend == "static" else f"{k.get('speed_mps', c.speed_mps):.1f} m/s"
    if trend not in ("crashed", "stopped", "static") and k.get("trend", "constant") != "constant":
        vel += f", {k['trend']} ({k['accel_mps2']:+.1f} m/s²)"
    ref = render_ref(c, box_style, properties=object_properties(c, rng))
    return (f"Object {i}: {ref}; velocity: {vel}; trend: {trend}; distance: {_distance_text(k, c)}; "
            f"reasoning: {reasoning(c, frame, rng)}")


def render_multiframe_answer(frames: Sequence[Frame], contexts: Sequence[ObjectContext], rng: random.Random,
                             box_style: BoxStyle | None = None, elaborate: bool = True,
                             layout: Layout | None = None) -> str:
    """``Summary: …`` (+ ``\\nElaboration:\\n…``) over a clip (module docstring); ``contexts`` come from the
    last frame, boxes are in the last frame."""
    frame = frames[-1]
    head = join_sentences(ego_sentence(frame, rng), _ego_change(frames, rng),
                          layout_sentence(layout.name, layout.lanes, rng) if layout else "")
    if not contexts:
        out = "Summary: " + join_sentences(head, rng.choice(
            ["No critical objects in the clip.", "Nothing critical over the last frames.",
             "No object in the clip needs a reaction."]))
        return out + ("\nElaboration:\n" + rng.choice(["Ego can keep its plan.", "No object requires a reaction."])
                      if elaborate else "")
    kins = [track_kinematics(frames, c.obj.track_id) for c in contexts]
    for c, k in zip(contexts, kins):
        c.extra.update(k)
    items = [f"{i}. {render_ref(c, box_style, properties=object_properties(c, rng))} "
             f"({k.get('trend_class', 'keeping its distance')})" for i, (c, k) in enumerate(zip(contexts, kins), 1)]
    lead = rng.choice(["Critical objects in the current frame:", "In the last frame the critical objects are:",
                       "Objects to watch now:"])
    out = "Summary: " + join_sentences(head, f"{lead} " + "; ".join(items) + ".")
    if elaborate:
        out += "\nElaboration:\n" + "\n".join(_kin_line(i, c, k, frame, rng, box_style)
                                               for i, (c, k) in enumerate(zip(contexts, kins), 1))
    return out
