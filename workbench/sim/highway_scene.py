"""What :class:`~workbench.sim.highway.HighwaySim` reports, and how it reads highway-env's scene: the
:class:`Snapshot` of one decision time and the :class:`StepRecord` of one decision interval; the conversion
of the ego and the road objects into the schema's ``Ego`` / ``Object`` (coordinates, velocities and boxes
as documented in :mod:`workbench.sim.highway`), their lane relations, the route's navigation command and
the neighbour lanes a lane change may enter. Importable from :mod:`workbench.sim.highway` too."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from workbench.sim import ensure_headless

ensure_headless()

import numpy as np  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from workbench.logs.categories import HIGHWAY, map_category  # noqa: E402
from workbench.logs.schema import Box2D, Box3D, Camera, Ego, Frame, Object  # noqa: E402
from workbench.sim import labels  # noqa: E402
from workbench.sim.ego import EgoVehicle  # noqa: E402

CAMERA = "BEV"
BOX_HEIGHT_M = 1.5  # nominal object height: highway-env is 2D


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass
class Snapshot:
    """What the logger sees at one decision time (before the decision is applied)."""

    image: np.ndarray  # H×W×3 uint8 RGB
    ego: Ego
    objects: list[Object]
    crashed: bool
    off_road: bool
    command: str
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass
class StepRecord:
    """What the ego did over one decision interval."""

    mean_steer_rad: float
    mean_accel_mps2: float
    v_start_mps: float
    v_end_mps: float
    lane_change_sides: list[int]
    road_end: bool  # the ego reached the end of a road with no successor
    deadlock: bool = False  # stopped for SimConfig.deadlock_s with nothing to wait for
    blocked: bool = False  # the same standstill behind a standing vehicle across the route (highway._route_blocked)

    @property
    def end_reason(self) -> str:
        """The episode end this interval gives by itself: ``road_end``, ``deadlock``, ``blocked`` or "" (a
        collision and leaving the road are the ego's state, read from the simulator)."""
        return "road_end" if self.road_end else "deadlock" if self.deadlock else "blocked" if self.blocked else ""


def ego_state(v: EgoVehicle) -> Ego:
    """The schema ``Ego`` of the ego vehicle ``v`` (world pose; velocity, acceleration in the ego frame)."""
    h = float(v.heading)
    beta = math.atan(0.5 * math.tan(float(v.action["steering"])))
    yaw_rate_cw = v.speed * math.sin(beta) / (v.LENGTH / 2)
    return Ego(position=(float(v.position[0]), -float(v.position[1]), 0.0), heading=_wrap(-h),
               speed=abs(float(v.speed)),
               velocity=(float(v.speed * math.cos(beta)), float(-v.speed * math.sin(beta))),
               acceleration=(float(v.action["acceleration"]), float(v.speed * -yaw_rate_cw)),
               yaw_rate=float(-yaw_rate_cw))


def lane_relation(ego: EgoVehicle, obj: Any) -> str:
    """Where ``obj`` is relative to ``ego``'s lane: ``oncoming``, ``crossing``, ``ego_lane``, ``left_lane``,
    ``right_lane`` or ``other``."""
    dh = abs(_wrap(float(obj.heading) - float(ego.heading)))
    if dh > math.radians(135):
        return "oncoming"
    if dh > math.radians(45):
        return "crossing"
    lane = ego.lane
    _, lat = lane.local_coordinates(obj.position)
    w = lane.width_at(lane.local_coordinates(ego.position)[0])
    if abs(lat) <= w / 2:
        return "ego_lane"
    if -1.5 * w <= lat < -w / 2:
        return "left_lane"
    if w / 2 < lat <= 1.5 * w:
        return "right_lane"
    return "other"


def road_objects(road: Any, ego: EgoVehicle, ego_velocity: tuple[float, float], *, radius_m: float,
                 image_size: tuple[int, int], step_index: int, track_id: Callable[[Any], str],
                 pixel_box: Callable[[Any], tuple[float, float, float, float]],
                 ) -> tuple[list[Object], dict[str, list[float]], dict[str, float]]:
    """Schema objects (``Object``) of the road objects within ``radius_m`` (``SimConfig.object_radius_m``),
    and their velocities relative to the ego (``track_id -> [forward, left]`` m/s, minus ``ego_velocity``: the
    logged ``Ego.velocity``, ego frame; see :mod:`workbench.sim.highway`), and each logged vehicle's
    longitudinal acceleration (``track_id -> m/s²``, < 0 braking: the one its controller applies now).
    ``image_size`` is the camera's (width, height) in px, ``step_index`` the decision step (for errors), ``track_id`` and ``pixel_box`` the
    simulation's (:meth:`~workbench.sim.highway.HighwaySim.track_id`, ``pixel_box``)."""
    h = float(ego.heading)
    ego_vel = np.asarray(ego_velocity, dtype=float)
    rel: dict[str, list[float]] = {}
    accelerations: dict[str, float] = {}
    fwd = np.array([math.cos(h), math.sin(h)])
    left = np.array([math.sin(h), -math.cos(h)])
    width, height = image_size
    out = []
    for obj in [*road.vehicles, *road.objects]:
        if obj is ego:
            continue
        tid = track_id(obj)  # assigned even when far, so ids do not depend on the radius
        d = np.asarray(obj.position, dtype=float) - np.asarray(ego.position, dtype=float)
        dist = float(np.hypot(*d))
        if dist > radius_m:
            continue
        # The nearest highway-env base class with an entry (a subclass of IDMVehicle is a car); none: LogError.
        name = next((c.__name__ for c in type(obj).__mro__ if c.__name__ in HIGHWAY), type(obj).__name__)
        category = map_category("highway", name, record=f"step {step_index}", field="objects.category")
        speed = float(getattr(obj, "speed", 0.0))
        vel = speed * np.array([math.cos(obj.heading), math.sin(obj.heading)])
        vel_ego = np.array([float(vel @ fwd), float(vel @ left)])
        rel[tid] = [round(float(v), 4) for v in vel_ego - ego_vel]
        action = getattr(obj, "action", None)
        if isinstance(action, dict) and "acceleration" in action:
            accelerations[tid] = round(float(action["acceleration"]), 4)
        x1, y1, x2, y2 = pixel_box(obj)
        full = (x2 - x1) * (y2 - y1)
        # Round before testing, so a sliver that rounds to zero width is not logged as an empty box.
        cx1, cy1 = round(max(0.0, x1), 2), round(max(0.0, y1), 2)
        cx2, cy2 = round(min(float(width), x2), 2), round(min(float(height), y2), 2)
        boxes = {}
        if cx2 > cx1 and cy2 > cy1 and full > 0:
            boxes[CAMERA] = Box2D(xyxy=(float(cx1), float(cy1), float(cx2), float(cy2)),
                                  visibility=min(1.0, round((cx2 - cx1) * (cy2 - cy1) / full, 4)), depth=None)
        attrs = ["vehicle.moving" if speed > 0.5 else "vehicle.stopped"] if isinstance(obj, Vehicle) else []
        if getattr(obj, "crashed", False):
            attrs.append("vehicle.crashed")
        box = Box3D(center=(round(float(d @ fwd), 4), round(float(d @ left), 4), BOX_HEIGHT_M / 2),
                    size=(float(obj.LENGTH), float(obj.WIDTH), BOX_HEIGHT_M),
                    yaw=round(_wrap(-(float(obj.heading) - h)), 6))
        out.append(Object(track_id=tid, category=category, box=box,
                          velocity=(round(float(vel_ego[0]), 4), round(float(vel_ego[1]), 4)),
                          attributes=attrs, boxes_2d=boxes, distance=round(dist, 4),
                          lane_relation=lane_relation(ego, obj), source_category=type(obj).__name__))
    return out, rel, accelerations


def route_command(ego: EgoVehicle, network: Any, turn: str | None, entry_road: tuple[str, str] | None,
                  exit_road: tuple[str, str] | None) -> str:
    """The route's command (``labels.nav_command``): the junction turn, or the lane drop ahead (``turn``,
    ``entry_road``, ``exit_road``: the route's, all None without a junction route)."""
    li = ego.lane_index
    long_m = ego.lane.local_coordinates(ego.position)[0]
    drop, drop_m = 0, math.inf
    successors = network.graph.get(li[1], {})
    if li[2] > 0 and successors and all(li[2] >= len(lanes) for lanes in successors.values()):
        drop, drop_m = -1, ego.lane.length - long_m  # the lanes that continue have lower ids: left
    if turn is None:
        return labels.nav_command(lane_drop_side=drop, lane_drop_remaining_m=drop_m)
    on_entry = tuple(li[:2]) == entry_road
    remaining = ego.lane.length - long_m if on_entry else math.inf
    return labels.nav_command(turn=turn, on_entry_road=on_entry, entry_remaining_m=remaining,
                              on_exit_road=tuple(li[:2]) == exit_road, lane_drop_side=drop,
                              lane_drop_remaining_m=drop_m)


def adjacent_lanes(ego: EgoVehicle, network: Any) -> dict[str, bool]:
    """Which neighbour lanes of the ego's road a lane change may enter (``agent.facts.lane_exists``): they
    exist and are not the merge's ending acceleration lane (``forbidden``, which ``EgoVehicle`` never enters)."""
    _from, _to, lane_id = ego.lane_index
    lanes = network.graph[_from][_to]
    ok = {i: not getattr(lanes[i], "forbidden", False) for i in range(len(lanes))}
    return {"left": ok.get(lane_id - 1, False), "right": ok.get(lane_id + 1, False)}


def merge_side(ego: EgoVehicle, network: Any) -> str | None:
    """The side on which the ego's lane joins the road beside it when it is a lane that ends (highway-env's
    ``forbidden`` lanes: the merge's on-ramp and acceleration lane), ``left`` / ``right``: where the last lane of
    that run has a neighbour lane that goes on; None on any other lane (``agent.facts``: merging traffic)."""
    index = tuple(ego.lane_index)
    if not getattr(network.get_lane(index), "forbidden", False):
        return None
    for _ in range(8):  # along the run of ending lanes (on-ramp, its curve, the acceleration lane) to its last
        lane = network.get_lane(index)
        nxt = network.next_lane(index, position=lane.position(lane.length, 0.0))
        if nxt == index or not getattr(network.get_lane(nxt), "forbidden", False):
            break
        index = nxt
    _from, _to, lane_id = index
    lanes = network.graph[_from][_to]
    for side, nid in (("left", lane_id - 1), ("right", lane_id + 1)):  # highway-env's lane ids grow to the right
        if 0 <= nid < len(lanes) and not getattr(lanes[nid], "forbidden", False):
            return side
    return None


def snapshot_frame(episode_id: str, index: int, timestamp_us: int, snap, image_path: str = "") -> Frame:
    """A schema ``Frame`` from a :class:`~workbench.sim.highway.Snapshot` (no controls / meta-action yet)."""
    h, w = (snap.image.shape[:2] if snap.image.size else (0, 0))
    return Frame(episode_id=episode_id, index=index, timestamp_us=timestamp_us, token=f"{episode_id}/{index}",
                 cameras={CAMERA: Camera(name=CAMERA, image_path=image_path, width=int(w), height=int(h))},
                 ego=snap.ego, command=snap.command, objects=list(snap.objects), crashed=snap.crashed,
                 off_road=snap.off_road, extras=dict(snap.extras))
