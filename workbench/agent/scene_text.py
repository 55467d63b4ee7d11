"""The scene description D: template text for a frame's critical objects (``scene.critical_contexts``).

Text comes only from the templates below, with several phrasings chosen by a seeded ``random.Random``, so a
given seed always gives the same text. The summary (ego state + every critical object as a
``<ref>…</ref>``) is what the memory bank stores as D and what the runner renders in the closed loop. Box
coordinates are optional: pass a :class:`BoxRenderer` (the instruction builder's ``BoxStyle``) to append
``<box>…</box>`` to refs; the agent layer itself renders none.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from typing import Protocol

from workbench.agent.scene import CriticalObjectPolicy, ObjectContext, critical_contexts
from workbench.agent.vocabulary import OBSTACLES, TRAFFIC_ELEMENTS
from workbench.logs.schema import Frame

COMMAND_TEXT: dict[str | None, str] = {
    "LEFT": "turning left", "RIGHT": "turning right", "STRAIGHT": "going straight", "LANE_FOLLOW": "following the lane",
    "CHANGE_LANE_LEFT": "changing to the left lane", "CHANGE_LANE_RIGHT": "changing to the right lane",
    None: "driving on"}
LANE_TEXT = {"ego_lane": "in the ego lane", "left_lane": "in the left lane", "right_lane": "in the right lane",
             "oncoming": "in the oncoming lane", "crossing": "across the ego path", "off_road": "off the road",
             "other": "outside the ego lane"}
MOTION_TEXT = {"stationary": ["stationary", "not moving", "standing still"],
               "same_direction": ["moving in the same direction", "travelling the same way as ego"],
               "oncoming": ["oncoming", "moving towards ego"],
               "crossing_left_to_right": ["crossing from left to right"],
               "crossing_right_to_left": ["crossing from right to left"],
               "moving": ["moving", "in motion"],
               "unknown": ["with unknown motion"]}
STOPPED_TEXT = ["stopped in traffic", "waiting, stopped"]
#: Scene layouts a source names (native simulator logs: ``frame.extras["scenario"]``), as a noun phrase.
LAYOUT_TEXT = {"highway": "a highway", "merge": "a highway with a merging on-ramp", "roundabout": "a roundabout",
               "intersection": "an intersection", "parking": "a parking lot", "racetrack": "a winding road",
               "two-way": "a two-way road"}
_LAYOUT_PREP = {"roundabout": "in", "intersection": "at", "parking": "in"}  # else "on"
#: Motions that say nothing about speed (no "at X m/s" after them).
SPEEDLESS_MOTIONS = ("stationary", "moving", "unknown")


class BoxRenderer(Protocol):
    """Renders the ``<box>`` coordinates of a pixel box on the original image of ``camera``."""

    def render(self, camera: str, xyxy: Sequence[float], size: tuple[int, int]) -> str: ...


def command_text(command: str | None) -> str:
    return COMMAND_TEXT.get(command, "driving on")


def article(noun: str) -> str:
    return "an" if noun[:1].lower() in "aeiou" else "a"


def where_text(ctx: ObjectContext) -> str:
    """``12 m ahead on the left`` (or the bare side when the distance is unknown)."""
    return f"{ctx.distance_m:.0f} m {ctx.side}" if ctx.distance_m is not None else ctx.side


def ego_known(frame: Frame) -> bool:
    """False for frames whose source has no ego state (DriveLM without nuScenes tables)."""
    return bool(frame.extras.get("ego_known", True))


def ego_speed(frame: Frame) -> float | None:
    """Ego speed, m/s, or None when the source has no ego state."""
    return frame.ego.speed if ego_known(frame) else None


def box_tag(ctx: ObjectContext, box_style: BoxRenderer | None) -> str:
    """``<box>coords</box>`` of the object's view, or ``""`` without a renderer or a 2-D box."""
    if box_style is None or ctx.xyxy is None or ctx.image_size is None or not ctx.camera:
        return ""
    return f"<box>{box_style.render(ctx.camera, ctx.xyxy, ctx.image_size)}</box>"


def object_properties(ctx: ObjectContext, rng: random.Random) -> str:
    """Short properties inside a ref: ``a red traffic light 23 m ahead``, ``a car 12 m ahead in the ego
    lane, moving in the same direction``."""
    noun = ctx.noun
    cat = ctx.obj.category
    if ctx.light_state:
        noun = f"{ctx.light_state} {noun}"
    elif ctx.appearance:
        noun = ctx.appearance
        # "No entry" names a sign, not a thing: keep the category noun for traffic elements.
        if cat in TRAFFIC_ELEMENTS and not any(w in noun.lower() for w in ("sign", "light")):
            noun = f"{noun} {ctx.noun}"
    if ctx.status == "crashed":
        noun = f"crashed {noun}"  # a wreck, not a car "standing still" in traffic
    text = f"{article(noun)} {noun} {where_text(ctx)}"
    if cat not in TRAFFIC_ELEMENTS and ctx.lane != "other":
        text += f" {LANE_TEXT[ctx.lane]}"
    if ctx.status == "stopped" and ctx.motion == "stationary":
        text += f", {rng.choice(STOPPED_TEXT)}"
    elif cat not in TRAFFIC_ELEMENTS + OBSTACLES and ctx.motion != "unknown" and ctx.status != "crashed":
        text += f", {rng.choice(MOTION_TEXT[ctx.motion])}"
    return text


def render_ref(ctx: ObjectContext, box_style: BoxRenderer | None, properties: str | None = None,
               rng: random.Random | None = None) -> str:
    """``<ref>In CAMERA, properties</ref><box>coords</box>`` (no ``<box>`` when ``box_style`` is None or
    the object has no 2-D box)."""
    props = properties if properties is not None else object_properties(ctx, rng or random.Random(0))
    view = ctx.camera or "the scene"
    return f"<ref>In {view}, {props}</ref>" + box_tag(ctx, box_style)


def ego_sentence(frame: Frame, rng: random.Random) -> str:
    """Ego's speed and next manoeuvre; ``""`` when the source has no ego state (nothing is said about what
    is unknown: a model should not learn to announce missing inputs)."""
    speed = frame.ego.speed
    cmd = command_text(frame.command)
    if not ego_known(frame):
        return ""
    if frame.command is None:  # speed known, route not (DriveLM with the CAN bus): no manoeuvre is invented
        if speed < 0.3:
            return rng.choice([f"Ego is stopped ({speed:.1f} m/s).", f"The ego vehicle stands still ({speed:.1f} m/s)."])
        return rng.choice([f"Ego drives at {speed:.1f} m/s.", f"The ego vehicle moves at {speed:.1f} m/s.",
                           f"Ego's speed is {speed:.1f} m/s."])
    if speed < 0.3:
        return rng.choice([f"Ego is stopped ({speed:.1f} m/s); next it is {cmd}.",
                           f"The ego vehicle stands still ({speed:.1f} m/s) and is {cmd} next."])
    return rng.choice([f"Ego is {cmd} at {speed:.1f} m/s.", f"The ego vehicle is {cmd} at {speed:.1f} m/s.",
                       f"Ego drives at {speed:.1f} m/s and is {cmd}."])


def render_summary(frame: Frame, contexts: Sequence[ObjectContext], rng: random.Random,
                   box_style: BoxRenderer | None = None) -> str:
    """The summary: ego state + every critical object as a ref (what the closed loop uses)."""
    head = ego_sentence(frame, rng)
    if not contexts:
        return join_sentences(head, rng.choice(["No critical objects are in view.", "There are no critical objects; "
                                                "the way ahead is clear.", "Nothing critical is in view."]))
    lead = rng.choice(["Critical objects:", "The critical objects are:", "Objects that matter:"])
    items = [f"{i}. {render_ref(c, box_style, rng=rng)}" for i, c in enumerate(contexts, 1)]
    return join_sentences(head, f"{lead} " + "; ".join(items) + ".")


def join_sentences(*parts: str) -> str:
    """Sentences joined by one space, empty ones left out."""
    return " ".join(p for p in parts if p)


def ego_motion_sentence(frame: Frame, rng: random.Random, min_accel_mps2: float = 0.5,
                        min_yaw_rate: float = 0.1) -> str:
    """How ego's speed (and, without a command, heading) changes now (``It is slowing down (-2.1 m/s²)``),
    from the log's ego acceleration (m/s², ego frame) and yaw rate (rad/s); ``""`` when steady or when the
    ego state is unknown."""
    if not ego_known(frame):
        return ""
    ax = frame.ego.acceleration[0]
    bits = []
    if ax <= -min_accel_mps2 and frame.ego.speed >= 0.3:
        bits.append(rng.choice([f"slowing down ({ax:.1f} m/s²)", f"braking at {-ax:.1f} m/s²"]))
    elif ax >= min_accel_mps2:
        bits.append(rng.choice([f"speeding up (+{ax:.1f} m/s²)", f"accelerating at {ax:.1f} m/s²"]))
    # A turn shows only when the command does not name one (its yaw can briefly swing the other way).
    if frame.command is None and abs(frame.ego.yaw_rate) >= min_yaw_rate and frame.ego.speed >= 0.3:
        bits.append(f"turning {'left' if frame.ego.yaw_rate > 0 else 'right'}")
    if not bits:
        return ""
    return rng.choice(["It is ", "Ego is "]) + " and ".join(bits) + "."


def layout_sentence(layout: str | None, lanes: int | None, rng: random.Random) -> str:
    """``The scene is a three-lane highway.`` from a source's named layout (``LAYOUT_TEXT`` keys) and lane
    count; ``""`` when the source names none."""
    place = LAYOUT_TEXT.get(layout or "")
    if place is None:
        return ""
    if lanes and layout in ("highway", "merge"):
        words = {2: "two", 3: "three", 4: "four", 5: "five"}.get(lanes, str(lanes))
        place = place.replace("a highway", f"a {words}-lane highway")
    prep = _LAYOUT_PREP.get(layout or "", "on")
    return rng.choice([f"The scene is {place}.", f"Ego is {prep} {place}.", f"Setting: {place}."])


def describe_frame(frame: Frame, policy: CriticalObjectPolicy | None = None, seed: int = 0,
                   box_style: BoxRenderer | None = None) -> tuple[str, list[ObjectContext]]:
    """Summary text of one frame with its critical objects (the memory bank's scene description D).

    Deterministic for a given ``seed``; refs carry no ``<box>`` unless ``box_style`` is given.
    """
    policy = policy or CriticalObjectPolicy()
    ctxs = critical_contexts(frame, policy)
    rng = random.Random(f"{seed}:{frame.episode_id}:{frame.index}")
    return render_summary(frame, ctxs, rng, box_style), ctxs
