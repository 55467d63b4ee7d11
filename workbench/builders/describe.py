"""Critical objects of a scene and the template text that describes them (summary + elaboration).

This module is shared by the instruction-data builder (``workbench build instruct``) and the memory-bank
builder (scene description D), so both describe a scene with the **same policy and templates**.

Stable API
----------
``CriticalObjectPolicy``                 the documented, configurable selection policy (a config dataclass)
``assess_object(obj, frame, policy)``    -> ``ObjectContext | None`` (None: not critical)
``critical_contexts(frame, policy)``     -> ``list[ObjectContext]``, ordered by importance, capped
``select_critical_objects(frame, policy)`` -> ``list[Object]`` (the objects of ``critical_contexts``)
``BoxStyle``                             how ``<box>`` coordinates are rendered (None: refs without boxes)
``render_ref(ctx, box_style)``           ``<ref>In CAM, properties</ref><box>coords</box>``
``render_summary(frame, contexts, rng, box_style=None)``     the short summary (used in the closed loop)
``render_elaboration(frame, contexts, rng, box_style=None)`` per object: semantic, spatial, motion, reasoning
``render_multiframe_summary(frames, contexts, rng, box_style=None)`` 5-frame summary with kinematics
``describe_frame(frame, policy, seed, box_style=None)``     -> ``(summary, contexts)`` convenience for D
``split_answer(text)``                   -> ``(summary, elaboration)`` of a rendered multi-view answer

Selection policy (all distances horizontal, metres, ego frame: x forward, y left)
---------------------------------------------------------------------------------
An object is *critical* when any rule fires; its importance is the best rule's priority plus a
closeness bonus ``1 / (1 + distance)``:

1. ``collision_risk`` (priority 6): constant-velocity time to closest approach ≤ ``ttc_s`` with a miss
   distance under ``collision_radius_m``.
2. ``traffic_control`` (5): traffic light or stop sign ahead (x > 0) within ``control_distance_m``.
3. ``vru_near_path`` (4): pedestrian / cyclist / animal ahead within ``vru_distance_m`` and laterally
   within ``vru_lateral_m`` of the ego path.
4. ``in_path`` (3): in the ego lane (``lane_relation`` or ``|y| ≤ lane_half_width_m``), ahead within
   ``path_distance_m``.
5. ``adjacent_lane`` (2): in a neighbouring lane (``|y| ≤ adjacent_lane_m``) from ``behind_m`` behind to
   ``adjacent_distance_m`` ahead.
6. ``annotated`` (1): the object has no 3-D position (DriveLM key objects) and ``keep_unlocated`` is on.

Objects must have a 2-D box with visibility ≥ ``min_visibility`` in one of ``cameras`` (when
``require_box_2d``; the view with the largest box is used; with ``project_missing_boxes`` a calibrated
camera without a stored box gets the projection of the 3-D box, e.g. CARLA logs). At most ``max_objects`` are kept, most
important first (ties: nearer first, then track id, so the order is deterministic).

Text comes only from the templates below, with several phrasings chosen by a seeded ``random.Random``.
"""

from __future__ import annotations

import math
import random
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

from workbench.builders.boxes import QWEN_DEFAULT_MAX_PIXELS, QWEN_DEFAULT_MIN_PIXELS, format_box
from workbench.errors import ConfigError
from workbench.logs.schema import LANE_RELATIONS, Box2D, Camera, Frame, Object

REASON_PRIORITY: dict[str, int] = {"collision_risk": 6, "traffic_control": 5, "vru_near_path": 4,
                                   "in_path": 3, "adjacent_lane": 2, "annotated": 1}
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle", "emergency_vehicle", "motorcycle")
VRUS = ("pedestrian", "bicycle", "animal")
CONTROLS = ("traffic_light", "stop_sign")
OBSTACLES = ("traffic_cone", "barrier", "debris")
MOTIONS = ("stationary", "same_direction", "oncoming", "crossing_left_to_right", "crossing_right_to_left", "moving",
           "unknown")

_NOUN = {"car": "car", "truck": "truck", "bus": "bus", "trailer": "trailer",
         "construction_vehicle": "construction vehicle", "emergency_vehicle": "emergency vehicle",
         "motorcycle": "motorcycle", "bicycle": "cyclist", "pedestrian": "pedestrian", "animal": "animal",
         "traffic_cone": "traffic cone", "barrier": "barrier", "debris": "piece of debris",
         "traffic_light": "traffic light", "traffic_sign": "traffic sign", "stop_sign": "stop sign",
         "other": "object"}
_COMMAND = {"LEFT": "turning left", "RIGHT": "turning right", "STRAIGHT": "going straight",
            "LANE_FOLLOW": "following the lane", "CHANGE_LANE_LEFT": "changing to the left lane",
            "CHANGE_LANE_RIGHT": "changing to the right lane", None: "driving on"}
_CAMERA_SIDE = {"FRONT": "ahead", "FRONT_LEFT": "ahead on the left", "FRONT_RIGHT": "ahead on the right",
                "BACK": "behind", "BACK_LEFT": "behind on the left", "BACK_RIGHT": "behind on the right",
                "LEFT": "on the left", "RIGHT": "on the right", "REAR": "behind"}
_LANE_TEXT = {"ego_lane": "in the ego lane", "left_lane": "in the left lane", "right_lane": "in the right lane",
              "oncoming": "in the oncoming lane", "crossing": "across the ego path", "off_road": "off the road",
              "other": "outside the ego lane"}
_MOTION_TEXT = {"stationary": ["stationary", "not moving", "standing still"],
                "same_direction": ["moving in the same direction", "travelling the same way as ego"],
                "oncoming": ["oncoming", "moving towards ego"],
                "crossing_left_to_right": ["crossing from left to right"],
                "crossing_right_to_left": ["crossing from right to left"],
                "moving": ["moving", "in motion"],
                "unknown": ["with unknown motion"]}


@dataclass
class CriticalObjectPolicy:
    """Which objects of a frame are critical (see the module docstring for the rules). Metres, seconds."""

    max_objects: int = 5
    cameras: list[str] | None = None  # views an object may be referred in (None: every camera of the frame)
    require_box_2d: bool = True
    min_visibility: float = 0.1  # Box2D.visibility, (0, 1]
    lane_half_width_m: float = 1.75
    adjacent_lane_m: float = 5.25
    path_distance_m: float = 50.0
    adjacent_distance_m: float = 25.0
    behind_m: float = 5.0
    ttc_s: float = 4.0
    collision_radius_m: float = 2.5
    control_distance_m: float = 60.0
    vru_distance_m: float = 25.0
    vru_lateral_m: float = 5.0
    stationary_speed_mps: float = 0.5
    keep_unlocated: bool = True
    project_missing_boxes: bool = True  # project the 3-D box into calibrated cameras lacking a 2-D box

    def validate(self) -> None:
        if self.max_objects < 0:
            raise ConfigError(f"policy.max_objects must be >= 0, got {self.max_objects}")
        if not 0.0 <= self.min_visibility <= 1.0:
            raise ConfigError(f"policy.min_visibility {self.min_visibility} is outside [0, 1]")
        for name in ("lane_half_width_m", "adjacent_lane_m", "path_distance_m", "adjacent_distance_m",
                     "ttc_s", "control_distance_m", "vru_distance_m", "vru_lateral_m"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"policy.{name} must be > 0, got {getattr(self, name)}")


@dataclass
class ObjectContext:
    """A critical object with everything the templates say about it."""

    obj: Object
    reasons: list[str]  # fired rules, most important first (keys of REASON_PRIORITY)
    score: float
    camera: str | None  # the view it is referred in
    xyxy: tuple[float, float, float, float] | None  # pixel box on the original image of ``camera``
    image_size: tuple[int, int] | None  # (width, height) of that original image
    distance_m: float | None  # horizontal distance from ego, m
    x_m: float | None  # ego frame, m (forward)
    y_m: float | None  # ego frame, m (left)
    lane: str  # one of LANE_RELATIONS ("other" when unknown)
    side: str  # "ahead", "ahead on the left", ... (text)
    motion: str  # one of MOTIONS
    speed_mps: float  # object's own speed, m/s
    ttc_s: float | None  # time to closest approach when a collision risk, s
    light_state: str | None = None  # "red" | "yellow" | "green" for traffic lights, when known
    appearance: str | None = None  # the source's short visual description ("white SUV", DriveLM), when known
    extra: dict = field(default_factory=dict)  # e.g. multi-frame kinematics

    @property
    def noun(self) -> str:
        return category_noun(self.obj)


@dataclass
class BoxStyle:
    """How ``<box>`` coordinates are rendered: ``box_format`` (see ``boxes.BOX_FORMATS``), the size of the
    image file each camera's image will be fed at (after a build-time resize; Qwen2.5-VL only) and the
    Qwen2.5-VL processor's min/max pixels."""

    box_format: str = "qwen2-vl"
    fed_sizes: dict[str, tuple[int, int]] | None = None  # camera -> (width, height) of the written image
    min_pixels: int = QWEN_DEFAULT_MIN_PIXELS
    max_pixels: int = QWEN_DEFAULT_MAX_PIXELS

    def render(self, camera: str, xyxy: Sequence[float], size: tuple[int, int]) -> str:
        fed = (self.fed_sizes or {}).get(camera)
        return format_box(xyxy, size, self.box_format, fed_size=fed, min_pixels=self.min_pixels,
                          max_pixels=self.max_pixels)


# ----------------------------------------------------------------------------------------------- geometry

def category_noun(obj: Object) -> str:
    """Human noun for an object's category (``bicycle`` -> ``cyclist``)."""
    return _NOUN.get(obj.category, obj.category.replace("_", " "))


def category_group(category: str) -> str:
    """Coarse group: vehicle, pedestrian, cyclist, traffic light, stop sign, traffic sign, obstacle, animal, other."""
    if category in VEHICLES:
        return "vehicle"
    return {"pedestrian": "pedestrian", "bicycle": "cyclist", "animal": "animal", "traffic_light": "traffic light",
            "stop_sign": "stop sign", "traffic_sign": "traffic sign"}.get(
        category, "obstacle" if category in OBSTACLES else "other")


def light_state(obj: Object) -> str | None:
    """``red`` / ``yellow`` / ``green`` from attributes like ``traffic_light.red`` (or bare ``red``)."""
    for a in obj.attributes:
        tail = a.rsplit(".", 1)[-1].lower()
        if tail in ("red", "yellow", "green"):
            return tail
        if tail == "amber":
            return "yellow"
    return None


def object_xy(obj: Object) -> tuple[float, float] | None:
    return None if obj.box is None else (float(obj.box.center[0]), float(obj.box.center[1]))


def object_distance(obj: Object) -> float | None:
    """Horizontal distance from ego, m (``obj.distance`` when the source gives it)."""
    if obj.distance is not None:
        return float(obj.distance)
    xy = object_xy(obj)
    return None if xy is None else math.hypot(*xy)


def side_of(x: float, y: float) -> str:
    """Bearing text of an ego-frame position (x forward, y left)."""
    ang = math.degrees(math.atan2(y, x))
    a = abs(ang)
    lr = "left" if ang > 0 else "right"
    if a <= 15:
        return "ahead"
    if a <= 70:
        return f"ahead on the {lr}"
    if a <= 110:
        return f"on the {lr}"
    if a <= 165:
        return f"behind on the {lr}"
    return "behind"


def camera_side(camera: str) -> str:
    key = camera.upper().removeprefix("CAM_").removeprefix("RGB_")
    return _CAMERA_SIDE.get(key, f"in {camera}")


def motion_of(obj: Object, policy: CriticalObjectPolicy) -> tuple[str, float]:
    """(motion class, own speed m/s) from the object's ego-frame velocity."""
    vx, vy = obj.velocity
    speed = math.hypot(vx, vy)
    if any(a.endswith(("parked", "stopped", "standing")) for a in obj.attributes) and speed < 1.0:
        return "stationary", speed
    if speed < policy.stationary_speed_mps:
        if obj.box is not None or obj.velocity != (0.0, 0.0):
            return "stationary", speed
        # No 3-D track (DriveLM alone): the source's status attribute is all we know.
        return ("moving" if any(a.endswith(".moving") for a in obj.attributes) else "unknown"), speed
    ang = abs(math.degrees(math.atan2(vy, vx)))
    if ang <= 35:
        return "same_direction", speed
    if ang >= 145:
        return "oncoming", speed
    # y is left: moving towards -y is moving from ego's left to ego's right.
    return ("crossing_left_to_right" if vy < 0 else "crossing_right_to_left"), speed


def lane_of(obj: Object, motion: str, policy: CriticalObjectPolicy) -> str:
    if obj.lane_relation in LANE_RELATIONS:
        return obj.lane_relation
    xy = object_xy(obj)
    if xy is None:
        return "other"
    y = xy[1]
    # A crosser outside the ego lane and moving further out has left the path: it is beside it, not across it.
    leaving = abs(y) > policy.lane_half_width_m and y * obj.velocity[1] > 0
    if motion.startswith("crossing") and not leaving:
        return "crossing"
    if abs(y) <= policy.lane_half_width_m:
        return "oncoming" if motion == "oncoming" and xy[0] > 0 else "ego_lane"
    if abs(y) <= policy.adjacent_lane_m:
        if motion == "oncoming":
            return "oncoming"
        return "left_lane" if y > 0 else "right_lane"
    return "other"


def time_to_collision(obj: Object, frame: Frame, policy: CriticalObjectPolicy) -> float | None:
    """Constant-velocity time of closest approach (s) when the miss distance is under
    ``collision_radius_m`` (plus half the object's width), else None."""
    xy = object_xy(obj)
    if xy is None:
        return None
    px, py = xy
    rvx = obj.velocity[0] - frame.ego.velocity[0]
    rvy = obj.velocity[1] - frame.ego.velocity[1]
    v2 = rvx * rvx + rvy * rvy
    if v2 < 1e-6:
        return None
    t = -(px * rvx + py * rvy) / v2
    if t <= 0:
        return None  # moving apart
    miss = math.hypot(px + rvx * t, py + rvy * t)
    radius = policy.collision_radius_m + (obj.box.size[1] / 2 if obj.box is not None else 0.0)
    return t if miss <= radius else None


def project_object(obj: Object, camera: Camera) -> Box2D | None:
    """2-D box of ``obj``'s 3-D box in ``camera`` (needs intrinsics and cam_to_ego), clipped to the image;
    None when it does not project (behind the camera, outside the image, no calibration)."""
    if obj.box is None or camera.intrinsics is None or camera.cam_to_ego is None:
        return None
    import numpy as np

    from workbench.logs.geometry import project_boxes

    ego_to_cam = np.linalg.inv(np.asarray(camera.cam_to_ego, dtype=float))
    corners = ego_to_cam[:3, :3] @ obj.box.corners() + ego_to_cam[:3, 3:4]
    proj = project_boxes(corners[None], np.asarray(camera.intrinsics, dtype=float), camera.width, camera.height)
    if not bool(proj.valid[0]):
        return None
    x1, y1, x2, y2 = (round(float(v), 1) for v in proj.xyxy[0])
    if x2 <= x1 or y2 <= y1:
        return None
    return Box2D((x1, y1, x2, y2), float(proj.visibility[0]), float(proj.depth[0]))


def best_view(obj: Object, cameras: Sequence[str], min_visibility: float,
              frame: Frame | None = None) -> tuple[str, tuple] | None:
    """(camera, xyxy) of the largest box of ``obj`` among ``cameras`` (ties: camera order). With ``frame``,
    a camera without a stored box gets one projected from the 3-D box (:func:`project_object`)."""
    best = None
    best_area = -1.0
    for cam in cameras:
        b = obj.boxes_2d.get(cam)
        if b is None and frame is not None and cam in frame.cameras:
            b = project_object(obj, frame.cameras[cam])
        if b is None or b.visibility < min_visibility:
            continue
        x1, y1, x2, y2 = b.xyxy
        area = max(0.0, x2 - x1) * max(0.0, y2 - y1)
        if area > best_area:
            best, best_area = (cam, tuple(float(v) for v in b.xyxy)), area
    return best


def assess_object(obj: Object, frame: Frame, policy: CriticalObjectPolicy) -> ObjectContext | None:
    """The context of ``obj`` when the policy finds it critical, else None."""
    cameras = policy.cameras if policy.cameras is not None else list(frame.cameras)
    cameras = [c for c in cameras if c in frame.cameras] or list(cameras)
    view = best_view(obj, cameras, policy.min_visibility, frame if policy.project_missing_boxes else None)
    if view is None and policy.require_box_2d:
        return None
    camera, xyxy = view if view is not None else (None, None)
    size = None
    if camera is not None and camera in frame.cameras:
        size = (frame.cameras[camera].width, frame.cameras[camera].height)
    motion, speed = motion_of(obj, policy)
    lane = lane_of(obj, motion, policy)
    xy = object_xy(obj)
    dist = object_distance(obj)
    reasons: list[str] = []
    ttc = None
    if xy is None:
        if policy.keep_unlocated:
            reasons.append("annotated")
    else:
        x, y = xy
        ttc = time_to_collision(obj, frame, policy)
        if ttc is not None and ttc <= policy.ttc_s:
            reasons.append("collision_risk")
        else:
            ttc = None
        if obj.category in CONTROLS and x > 0 and dist is not None and dist <= policy.control_distance_m:
            reasons.append("traffic_control")
        if (obj.category in VRUS and x > 0 and dist is not None and dist <= policy.vru_distance_m
                and abs(y) <= policy.vru_lateral_m):
            reasons.append("vru_near_path")
        if (obj.category not in CONTROLS and obj.category != "traffic_sign" and lane in ("ego_lane", "crossing")
                and x > 0 and dist is not None and dist <= policy.path_distance_m
                and (lane == "ego_lane" or abs(y) <= policy.adjacent_lane_m)):
            reasons.append("in_path")
        if (obj.category not in CONTROLS and lane in ("left_lane", "right_lane", "oncoming")
                and -policy.behind_m <= x <= policy.adjacent_distance_m):
            reasons.append("adjacent_lane")
    if not reasons:
        return None
    reasons.sort(key=lambda r: -REASON_PRIORITY[r])
    score = REASON_PRIORITY[reasons[0]] + (1.0 / (1.0 + dist) if dist is not None else 0.0)
    side = side_of(*xy) if xy is not None else (camera_side(camera) if camera else "nearby")
    return ObjectContext(obj=obj, reasons=reasons, score=score, camera=camera, xyxy=xyxy, image_size=size,
                         distance_m=dist, x_m=None if xy is None else xy[0], y_m=None if xy is None else xy[1],
                         lane=lane, side=side, motion=motion, speed_mps=speed, ttc_s=ttc,
                         light_state=light_state(obj) if obj.category == "traffic_light" else None,
                         appearance=appearance_of(obj, frame))


def appearance_of(obj: Object, frame: Frame, max_words: int = 5) -> str | None:
    """A short visual description the source gives for the object (DriveLM ``Visual_description``, kept by
    the reader in ``frame.extras["drivelm_objects"]``), as a noun phrase: ``"White SUV."`` -> ``"white SUV"``."""
    info = (frame.extras.get("drivelm_objects") or {}).get(obj.track_id) or {}
    text = str(info.get("visual_description") or "").strip().rstrip(".").strip()
    if not text or len(text.split()) > max_words:
        return None
    return text[0].lower() + text[1:]


def critical_contexts(frame: Frame, policy: CriticalObjectPolicy) -> list[ObjectContext]:
    """Critical objects of ``frame`` with their context, most important first, at most ``max_objects``."""
    out = [c for c in (assess_object(o, frame, policy) for o in frame.objects) if c is not None]
    out.sort(key=lambda c: (-c.score, c.distance_m if c.distance_m is not None else math.inf, c.obj.track_id))
    return out[: policy.max_objects]


def select_critical_objects(frame: Frame, policy: CriticalObjectPolicy) -> list[Object]:
    """The critical objects of ``frame`` (see :func:`critical_contexts`)."""
    return [c.obj for c in critical_contexts(frame, policy)]


# ----------------------------------------------------------------------------------------------- text

def command_text(command: str | None) -> str:
    return _COMMAND.get(command, "driving on")


def _article(noun: str) -> str:
    return "an" if noun[:1].lower() in "aeiou" else "a"


def object_properties(ctx: ObjectContext, rng: random.Random) -> str:
    """Short properties inside a ref: ``a red traffic light 23 m ahead``, ``a car 12 m ahead in the ego
    lane, moving in the same direction``."""
    noun = ctx.noun
    if ctx.light_state:
        noun = f"{ctx.light_state} {noun}"
    elif ctx.appearance:
        noun = ctx.appearance
        # "No entry" names a sign, not a thing: keep the category noun for traffic elements.
        if ctx.obj.category in CONTROLS + ("traffic_sign",) and not any(w in noun.lower() for w in ("sign", "light")):
            noun = f"{noun} {ctx.noun}"
    parts = [f"{_article(noun)} {noun}"]
    if ctx.distance_m is not None:
        parts.append(f"{ctx.distance_m:.0f} m {ctx.side}")
    else:
        parts.append(ctx.side)
    text = " ".join(parts)
    if ctx.obj.category not in CONTROLS and ctx.obj.category != "traffic_sign" and ctx.lane != "other":
        text += f" {_LANE_TEXT[ctx.lane]}"
    if ctx.obj.category not in CONTROLS + OBSTACLES + ("traffic_sign",) and ctx.motion != "unknown":
        text += f", {rng.choice(_MOTION_TEXT[ctx.motion])}"
    return text


def render_ref(ctx: ObjectContext, box_style: BoxStyle | None, properties: str | None = None,
               rng: random.Random | None = None) -> str:
    """``<ref>In CAMERA, properties</ref><box>coords</box>`` (no ``<box>`` when ``box_style`` is None or
    the object has no 2-D box)."""
    props = properties if properties is not None else object_properties(ctx, rng or random.Random(0))
    view = ctx.camera or "the scene"
    ref = f"<ref>In {view}, {props}</ref>"
    if box_style is not None and ctx.xyxy is not None and ctx.image_size is not None and ctx.camera:
        ref += f"<box>{box_style.render(ctx.camera, ctx.xyxy, ctx.image_size)}</box>"
    return ref


def ego_known(frame: Frame) -> bool:
    """False for frames whose source has no ego state (DriveLM without nuScenes tables)."""
    return bool(frame.extras.get("ego_known", True))


def ego_sentence(frame: Frame, rng: random.Random) -> str:
    speed = frame.ego.speed
    cmd = command_text(frame.command)
    if not ego_known(frame):
        return rng.choice(["The ego vehicle's own state is not given.", "Ego's speed is not known."])
    if speed < 0.3:
        return rng.choice([f"Ego is stopped ({speed:.1f} m/s); next it is {cmd}.",
                           f"The ego vehicle stands still ({speed:.1f} m/s) and is {cmd} next."])
    return rng.choice([f"Ego is {cmd} at {speed:.1f} m/s.", f"The ego vehicle is {cmd} at {speed:.1f} m/s.",
                       f"Ego drives at {speed:.1f} m/s and is {cmd}."])


def render_summary(frame: Frame, contexts: Sequence[ObjectContext], rng: random.Random,
                   box_style: BoxStyle | None = None) -> str:
    """The summary: ego state + every critical object as a ref (what the closed loop uses)."""
    head = ego_sentence(frame, rng)
    if not contexts:
        return head + " " + rng.choice(["No critical objects are in view.", "There are no critical objects; "
                                        "the way ahead is clear.", "Nothing critical is in view."])
    lead = rng.choice(["Critical objects:", "The critical objects are:", "Objects that matter:"])
    items = [f"{i}. {render_ref(c, box_style, rng=rng)}" for i, c in enumerate(contexts, 1)]
    return f"{head} {lead} " + "; ".join(items) + "."


def _where(ctx: ObjectContext) -> str:
    """``12 m ahead on the left`` (or the bare side when the distance is unknown)."""
    return f"{ctx.distance_m:.0f} m {ctx.side}" if ctx.distance_m is not None else ctx.side


def _ego_speed(frame: Frame) -> float | None:
    return frame.ego.speed if ego_known(frame) else None


_TAG_ID_RE = re.compile(r"<\s*(c\d+)\s*,\s*([A-Za-z_]+)\s*,[^<>]*>")


def drivelm_facts(frame: Frame, track_id: str) -> dict[str, str]:
    """What the frame's DriveLM QA says about one key object (its c-tag ``track_id``), for reasoning that
    quotes the source rather than guessing. Keys (each only when a QA gives it): ``ego_action`` (the action
    the planning QA gives for ego with respect to the object, e.g. ``keep going at the same speed``),
    ``because`` (its reason), ``future`` (predicted future state), ``in_ego_direction`` (``yes``/``no``),
    ``collision`` (collision probability when ego goes straight), ``meaning`` (what a sign means),
    ``status`` (its moving status, e.g. ``going ahead``)."""
    info = (frame.extras.get("drivelm_objects") or {}).get(track_id)
    if not info or not frame.qa:
        return {}
    out: dict[str, str] = {}

    def clean(s: str) -> str:
        s = _TAG_ID_RE.sub("it", s.strip()).strip().rstrip(".").strip()
        return s[:1].lower() + s[1:]

    for q in frame.qa:
        tags = [m.group(1) for m in _TAG_ID_RE.finditer(q.question)]
        if tags != [track_id]:  # only questions about this object alone
            continue
        ql, a = q.question.lower(), q.answer.strip()
        if "what actions could the ego vehicle take based on" in ql:
            m = re.search(r"action is to ([^,.;]+)", a, re.I)
            r = re.search(r"reason(?: being| is)? that ([^,.;]+)", a, re.I)
            if m:
                out.setdefault("ego_action", clean(m.group(1)))
            if r:
                out.setdefault("because", clean(r.group(1)))
        elif "most possible action of the ego vehicle" in ql and a:
            out.setdefault("ego_action", clean(a))
        elif "future state of" in ql and a:
            # "Keep going straight." or "The future state of <c3,...> is to decelerate ..."
            out.setdefault("future", re.sub(r"^the future state of it is (?:to )?", "", clean(a)))
        elif "in the moving direction of the ego vehicle" in ql and a:
            out.setdefault("in_ego_direction", "yes" if a.lower().startswith("yes") else "no")
        elif "probability of colliding with" in ql and a:
            out.setdefault("collision", clean(a))
        elif re.search(r"what does .* mean", ql) and a:
            out.setdefault("meaning", clean(a))
        elif "moving status of" in ql and a:
            out.setdefault("status", clean(a))
    return out


def _drivelm_reasoning(ctx: ObjectContext, frame: Frame, rng: random.Random) -> str | None:
    """Reasoning for a DriveLM key object from the frame's own QA (None when the QA says nothing useful)."""
    f = drivelm_facts(frame, ctx.obj.track_id)
    if not f:
        return None
    facts = []
    if "meaning" in f:
        facts.append(f"it means {f['meaning']}")
    if f.get("in_ego_direction") == "yes":
        facts.append(rng.choice(["it is in ego's direction of travel", "it lies in the way ego is heading"]))
    elif f.get("in_ego_direction") == "no":
        facts.append(rng.choice(["it is not in ego's direction of travel", "it is outside the way ego is heading"]))
    if "future" in f:
        facts.append(rng.choice([f"it will {f['future']}", f"next it is expected to {f['future']}"]))
    text = " and ".join(facts) if len(facts) <= 2 else ", ".join(facts[:-1]) + " and " + facts[-1]
    if "ego_action" in f:
        act = f["ego_action"]
        why = f": {f['because']}" if "because" in f else ""
        if text:
            text += rng.choice([f", so ego should {act}{why}", f"; ego should {act}{why}"])
        else:
            text = rng.choice([f"ego should {act}{why}", f"with it in view ego should {act}{why}"])
    if "collision" in f:
        text += f" (collision risk if ego keeps straight on: {f['collision']})"
    return (text + ".") if text else None


def reasoning(ctx: ObjectContext, frame: Frame, rng: random.Random) -> str:
    """Why the object matters to ego's next decision (behavioural reasoning), as specific as the data allow:
    distance, lane, motion, own speed against ego's, time to collision, light state and the command. For an
    object without a 3-D position (DriveLM) it restates what the source's own QA says about it, never a
    distance or lane the data do not give."""
    cmd = command_text(frame.command)
    noun, side = ctx.noun, ctx.side
    where = _where(ctx)
    cat = ctx.obj.category
    r = ctx.reasons[0]
    ego_v = _ego_speed(frame)
    v = ctx.speed_mps
    if cat == "traffic_light":
        state = ctx.light_state
        if state in ("red", "yellow"):
            act = "stop before the stop line" if state == "red" else "prepare to stop"
            if ctx.distance_m is not None and ego_v is not None and ego_v > 0.5:
                act += f" ({ctx.distance_m / ego_v:.1f} s away at the current {ego_v:.1f} m/s)"
            return rng.choice([f"a {state} traffic light {where} matters while {cmd}: {act}.",
                               f"the light {where} is {state} and ego is {cmd}, so ego must {act}."])
        if state == "green":
            return rng.choice([f"a green traffic light {where}: ego may proceed while {cmd}, watching for crossing "
                               "traffic.", f"the light {where} is green, so ego can keep {cmd} but should stay alert."])
        return rng.choice([f"a traffic light {where} matters while {cmd}: slow down and check its state.",
                           f"ego is approaching a traffic light {where} while {cmd}; its state decides whether to "
                           "stop, so slow down until it is clear."])
    if cat == "stop_sign":
        return rng.choice([f"a stop sign {where} matters while {cmd}: stop at the intersection.",
                           f"because of the stop sign {where}, ego must come to a full stop at the intersection "
                           f"before {cmd}."])
    if r == "annotated":
        src = _drivelm_reasoning(ctx, frame, rng)
        if src is not None:
            return src
        what = "moving" if ctx.motion == "moving" else ("stationary" if ctx.motion == "stationary" else None)
        head = f"the source marks this {noun} {side}" + (f" ({what})" if what else "") + " as a key object"
        return head + rng.choice([f"; ego should keep it in view while {cmd}.",
                                  f": ego's next move has to account for it while {cmd}."])
    if r == "collision_risk":
        vru = cat in VRUS
        act = "slow down and yield" if vru else "slow down or brake to avoid a collision"
        if ctx.motion == "stationary":
            # A standing object does not "reach" anything: ego closes on it.
            return rng.choice([f"ego would reach the stationary {noun} {where} in about {ctx.ttc_s:.1f} s on its "
                               f"current course: {act}.",
                               f"the {noun} {where} is not moving and lies on ego's course, about {ctx.ttc_s:.1f} s "
                               f"away, so ego should {'yield and be ready to stop' if vru else 'brake'}."])
        return rng.choice([f"the {noun} {where}, {_motion_phrase(ctx, rng)}, may reach ego's path in about "
                           f"{ctx.ttc_s:.1f} s: {act}.",
                           f"on the current course the {noun} {where} comes close to ego within {ctx.ttc_s:.1f} s, "
                           f"so ego should {'yield and be ready to stop' if vru else 'brake'}."])
    if r == "vru_near_path":
        lat = abs(ctx.y_m) if ctx.y_m is not None else None
        gap = f", {lat:.1f} m to the {'left' if (ctx.y_m or 0) > 0 else 'right'} of ego's path" if lat is not None else ""
        if ctx.motion.startswith("crossing"):
            y = ctx.y_m or 0.0
            towards = (y > 0) == (ctx.motion == "crossing_left_to_right") or abs(y) <= 0.5
            if not towards:
                return rng.choice([f"the {noun} {where}{gap}, is crossing away from ego's path: keep watching it "
                                   "and pass slowly.", f"a {noun} {where}{gap}, has crossed ego's path and is moving "
                                   "away; ego may go on slowly but stay ready to stop."])
            return rng.choice([f"the {noun} {where}{gap}, is crossing towards ego's path: slow down and yield.",
                               f"a {noun} crossing {where}{gap}, is heading into ego's path: ego must give way and be "
                               "ready to stop."])
        if ctx.motion == "stationary":
            return rng.choice([f"a {noun} stands {where}{gap}: pass slowly and be ready to stop if it steps in.",
                               f"the {noun} {where}{gap} is not moving but could step into ego's path, so ego "
                               "should slow down."])
        return rng.choice([f"a vulnerable {noun} {where}{gap} is near ego's path: slow down and yield if it moves in.",
                           f"the {noun} {where}{gap} could enter ego's path, so ego should be ready to stop."])
    if r == "in_path":
        if ctx.lane == "crossing" or ctx.motion.startswith("crossing"):
            return rng.choice([f"the {noun} {where} is crossing ego's path: yield before proceeding.",
                               f"the {noun} crosses ego's path {where}, so ego must give way."])
        if cat in OBSTACLES:
            return f"{_article(noun)} {noun} lies in ego's lane {where}: slow down and steer around it or stop while {cmd}."
        if ctx.motion == "stationary":
            return rng.choice([f"it is stopped in ego's lane {where}: slow down and stop behind it or change lanes.",
                               f"a stationary {noun} blocks ego's lane {where}, so ego has to slow down."])
        if ctx.motion == "oncoming":
            return f"the {noun} {where} is oncoming in ego's lane: slow down and keep to the side."
        if ego_v is not None and v < ego_v - 1.0:
            return rng.choice([f"the leading {noun} {where} is slower than ego ({v:.1f} vs {ego_v:.1f} m/s): "
                               f"slow down to keep a safe gap while {cmd}.",
                               f"ego closes on the {noun} {where} at {ego_v - v:.1f} m/s, so it should ease off "
                               "and keep the gap."])
        return rng.choice([f"the {noun} {where} in ego's lane sets ego's safe speed: keep the gap and slow down if it "
                           f"brakes while {cmd}.", f"as the leading {noun} ({where}, {v:.1f} m/s), it sets ego's safe "
                           "speed: keep the gap."])
    if r == "adjacent_lane":
        lr = "left" if ctx.lane == "left_lane" or (ctx.y_m or 0) > 0 else "right"
        if frame.command == f"CHANGE_LANE_{lr.upper()}":
            return (f"the {noun} {where} occupies the {lr} lane, so ego must wait for a gap before changing lanes to "
                    f"the {lr}.")
        if ctx.lane == "oncoming":
            if ctx.x_m is not None and ctx.x_m < -1.0:
                return rng.choice([f"the oncoming {noun} {where} has already passed ego: keep to ego's lane.",
                                   f"the oncoming {noun} is past ego ({where}); it no longer limits ego's plan."])
            if frame.command == "LEFT":
                return f"ego is turning left across the oncoming {noun} {where}: wait until it has passed."
            return rng.choice([f"oncoming {noun} {where}: ego should stay in its lane and not turn across it.",
                               f"the oncoming {noun} {where} approaches at {v:.1f} m/s: stay in ego's lane and do "
                               "not cut across it."])
        if ctx.motion == "stationary":
            return rng.choice([f"a stopped {noun} in the {lr} lane {where}: it narrows the road on the {lr}, so pass "
                               "it with care.", f"the {noun} {where} stands in the {lr} lane; ego can pass while "
                               f"{cmd} but should watch for a door or a sudden pull-out."])
        return rng.choice([f"the {noun} {where} in the {lr} lane ({v:.1f} m/s) could cut in while ego is {cmd}.",
                           f"it drives beside ego in the {lr} lane {where} and could cut in, so keep the lateral gap."])
    if r == "traffic_control":
        return f"{_article(noun)} {noun} {where}: follow its rule while {cmd}."
    return rng.choice([f"the {noun} {where} is close to ego's way while {cmd}.",
                       f"ego's next move while {cmd} has to account for the {noun} {where}."])


def _motion_phrase(ctx: ObjectContext, rng: random.Random) -> str:
    m = rng.choice(_MOTION_TEXT[ctx.motion])
    if ctx.motion not in ("stationary", "moving", "unknown"):
        m += f" at {ctx.speed_mps:.1f} m/s"
    return m


def render_elaboration(frame: Frame, contexts: Sequence[ObjectContext], rng: random.Random,
                       box_style: BoxStyle | None = None) -> str:
    """Per critical object: semantic, spatial, motion attributes and behavioural reasoning."""
    if not contexts:
        return rng.choice(["No object requires a reaction.", "Ego can keep its plan; nothing critical is present."])
    lines = []
    for i, c in enumerate(contexts, 1):
        # The source's own look of the object (DriveLM "white sedan") when it gives one.
        noun = f"{c.light_state} {c.noun}" if c.light_state else (c.appearance or c.noun)
        sem = f"{noun} ({category_group(c.obj.category)})"
        box = ""
        if box_style is not None and c.xyxy is not None and c.image_size is not None and c.camera:
            box = f"<box>{box_style.render(c.camera, c.xyxy, c.image_size)}</box> "
        where = f"in {c.camera}, " if c.camera else ""
        is_control = c.obj.category in CONTROLS or c.obj.category == "traffic_sign"
        # Without a 3-D position (DriveLM alone) the lane is unknown: say nothing rather than guess.
        lane_known = c.x_m is not None or c.obj.lane_relation is not None
        spatial = f"{box}{where}" + ("" if is_control or not lane_known else f"{_LANE_TEXT.get(c.lane, 'outside the ego lane')}, ")
        spatial += f"{c.distance_m:.1f} m {c.side}" if c.distance_m is not None else c.side
        motion = "static traffic element" if is_control else rng.choice(_MOTION_TEXT[c.motion])
        if not is_control and c.motion not in ("stationary", "moving", "unknown"):
            motion += f" at {c.speed_mps:.1f} m/s"
        if not is_control and c.x_m is None:  # no 3-D track (DriveLM): the source's moving status, if any
            status = drivelm_facts(frame, c.obj.track_id).get("status")
            if status and status not in motion:
                motion += f" ({status})"
        lines.append(f"Object {i}: semantic: {sem}; spatial: {spatial}; motion: {motion}; "
                     f"reasoning: {reasoning(c, frame, rng)}")
    return "\n".join(lines)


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


def describe_frame(frame: Frame, policy: CriticalObjectPolicy | None = None, seed: int = 0,
                   box_style: BoxStyle | None = None) -> tuple[str, list[ObjectContext]]:
    """Summary text of one frame with its critical objects (the memory bank's scene description D).

    Deterministic for a given ``seed``; refs carry no ``<box>`` unless ``box_style`` is given.
    """
    policy = policy or CriticalObjectPolicy()
    ctxs = critical_contexts(frame, policy)
    rng = random.Random(f"{seed}:{frame.episode_id}:{frame.index}")
    return render_summary(frame, ctxs, rng, box_style), ctxs
