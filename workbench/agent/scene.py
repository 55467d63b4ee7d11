"""Critical objects of a scene: the selection policy and the geometry each object is judged by.

Shared by the instruction-data builder, the memory-bank builder (scene description D) and the runner, so
all of them pick the **same objects**; ``scene_text`` turns the result into words.

Selection policy (all distances horizontal, metres, ego frame: x forward, y left)
---------------------------------------------------------------------------------
An object is *critical* when any rule fires; its importance is the best rule's priority plus a
closeness bonus ``1 / (1 + distance)``:

1. ``collision_risk`` (priority 6): the time the object comes close to the ego is ≤ ``ttc_s``: the source's
   prediction along the lanes' paths when it logs one (``frame.extras["path_conflicts"]``, the simulator), else
   the constant-velocity time to closest approach with a miss distance under ``collision_radius_m``.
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
camera without a stored box gets the projection of the 3-D box, e.g. CARLA logs). At most ``max_objects`` are
kept, most important first (ties: nearer first, then track id, so the order is deterministic).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from workbench.agent.vocabulary import CONTROLS, TRAFFIC_ELEMENTS, VRUS, category_noun
from workbench.errors import ConfigError
from workbench.logs.geometry import project_boxes
from workbench.logs.schema import LANE_RELATIONS, Box2D, Camera, Frame, Object

REASON_PRIORITY: dict[str, int] = {"collision_risk": 6, "traffic_control": 5, "vru_near_path": 4,
                                   "in_path": 3, "adjacent_lane": 2, "annotated": 1}
_CAMERA_SIDE = {"FRONT": "ahead", "FRONT_LEFT": "ahead on the left", "FRONT_RIGHT": "ahead on the right",
                "BACK": "behind", "BACK_LEFT": "behind on the left", "BACK_RIGHT": "behind on the right",
                "LEFT": "on the left", "RIGHT": "on the right", "REAR": "behind"}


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
    motion: str  # one of vocabulary.MOTIONS
    speed_mps: float  # object's own speed, m/s
    ttc_s: float | None  # time to closest approach when a collision risk, s
    light_state: str | None = None  # "red" | "yellow" | "green" for traffic lights, when known
    appearance: str | None = None  # the source's short visual description ("white SUV", DriveLM), when known
    status: str | None = None  # "crashed" | "stopped" from the source's attributes (``vehicle.crashed`` ...)
    extra: dict = field(default_factory=dict)  # e.g. multi-frame kinematics

    @property
    def noun(self) -> str:
        return category_noun(self.obj.category)


# ----------------------------------------------------------------------------------------------- geometry

def light_state(obj: Object) -> str | None:
    """``red`` / ``yellow`` / ``green`` from attributes like ``traffic_light.red`` (or bare ``red``)."""
    for a in obj.attributes:
        tail = a.rsplit(".", 1)[-1].lower()
        if tail in ("red", "yellow", "green"):
            return tail
        if tail == "amber":
            return "yellow"
    return None


def status_of(obj: Object) -> str | None:
    """``crashed`` / ``stopped`` when the source says so (``vehicle.crashed``, ``vehicle.stopped``; the
    simulator marks vehicles that collided or stand still in traffic), else None."""
    tails = {a.rsplit(".", 1)[-1].lower() for a in obj.attributes}
    if "crashed" in tails:
        return "crashed"
    if "stopped" in tails:
        return "stopped"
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
    if any(a.endswith(("parked", "stopped", "standing", "crashed")) for a in obj.attributes) and speed < 1.0:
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


def predicted_conflict(obj: Object, frame: Frame) -> tuple[bool, float | None]:
    """(assessed, time s) of the source's own conflict prediction for ``obj``: the simulator follows every
    crossing / oncoming road user and the ego along their lanes and routes (``frame.extras["path_conflicts"]``,
    :mod:`workbench.sim.highway_paths`: ``{track_id: {"t_s": first time they come close, or None}}``).
    ``(False, None)`` when the source predicted nothing for it (nuScenes, CARLA: use :func:`time_to_collision`)."""
    given = frame.extras.get("path_conflicts")
    if not isinstance(given, dict) or not isinstance(given.get(obj.track_id), dict):
        return False, None
    t = given[obj.track_id].get("t_s")
    return True, (float(t) if isinstance(t, (int, float)) else None)


def conflict_time(obj: Object, frame: Frame, policy: CriticalObjectPolicy) -> float | None:
    """When ``obj`` comes close to the ego (s), None when it does not: the source's prediction along the lanes'
    paths when it made one (:func:`predicted_conflict`), else the constant-velocity straight-line test
    (:func:`time_to_collision`)."""
    assessed, t = predicted_conflict(obj, frame)
    return t if assessed else time_to_collision(obj, frame, policy)


def project_object(obj: Object, camera: Camera) -> Box2D | None:
    """2-D box of ``obj``'s 3-D box in ``camera`` (needs intrinsics and cam_to_ego), clipped to the image;
    None when it does not project (behind the camera, outside the image, no calibration)."""
    if obj.box is None or camera.intrinsics is None or camera.cam_to_ego is None:
        return None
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


# ----------------------------------------------------------------------------------------------- policy

def _located_reasons(obj: Object, xy: tuple[float, float], dist: float | None, lane: str, frame: Frame,
                     policy: CriticalObjectPolicy) -> tuple[list[str], float | None]:
    """The rules (module docstring, 1-5) that fire for an object with a 3-D position, and its TTC (s)."""
    x, y = xy
    cat = obj.category
    ttc = conflict_time(obj, frame, policy)
    if ttc is not None and ttc > policy.ttc_s:
        ttc = None
    near = dist is not None
    fired = {
        "collision_risk": ttc is not None,
        "traffic_control": cat in CONTROLS and x > 0 and near and dist <= policy.control_distance_m,
        "vru_near_path": (cat in VRUS and x > 0 and near and dist <= policy.vru_distance_m
                          and abs(y) <= policy.vru_lateral_m),
        "in_path": (cat not in TRAFFIC_ELEMENTS and lane in ("ego_lane", "crossing") and x > 0 and near
                    and dist <= policy.path_distance_m and (lane == "ego_lane" or abs(y) <= policy.adjacent_lane_m)),
        "adjacent_lane": (cat not in CONTROLS and lane in ("left_lane", "right_lane", "oncoming")
                          and -policy.behind_m <= x <= policy.adjacent_distance_m),
    }
    return [r for r, on in fired.items() if on], ttc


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
    if xy is None:
        reasons, ttc = (["annotated"] if policy.keep_unlocated else []), None
    else:
        reasons, ttc = _located_reasons(obj, xy, dist, lane, frame, policy)
    if not reasons:
        return None
    reasons.sort(key=lambda r: -REASON_PRIORITY[r])
    score = REASON_PRIORITY[reasons[0]] + (1.0 / (1.0 + dist) if dist is not None else 0.0)
    side = side_of(*xy) if xy is not None else (camera_side(camera) if camera else "nearby")
    return ObjectContext(obj=obj, reasons=reasons, score=score, camera=camera, xyxy=xyxy, image_size=size,
                         distance_m=dist, x_m=None if xy is None else xy[0], y_m=None if xy is None else xy[1],
                         lane=lane, side=side, motion=motion, speed_mps=speed, ttc_s=ttc,
                         light_state=light_state(obj) if obj.category == "traffic_light" else None,
                         appearance=appearance_of(obj, frame), status=status_of(obj))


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
