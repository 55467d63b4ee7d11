"""Where highway-env's road users will be: paths along their lanes and routes, the conflicts those paths give with
the ego's own path, and what the lanes beside the ego are. :meth:`~workbench.sim.highway.HighwaySim.observe`
logs both in the frame (``Frame.extras``), for :mod:`workbench.agent.facts` to state.

Conflicts (``extras["path_conflicts"]``: ``{track_id: {"t_s": float | None, "gap_m": float}}``, one entry per
object assessed: crossing, oncoming, ``other`` and neighbour-lane road users within reach). Every path follows the
vehicle's route through highway-env's lanes (straight, circular, sine) as its controller does (:func:`lane_path`).
Another vehicle keeps its speed or, an IDM car, speeds up towards its target speed as highway-env's IDM does on a
free road (:func:`travel_m`). The ego is placed anywhere between holding its speed and accelerating at
``labels.THROTTLE_FULL_MPS2`` up to the speed limit: whether driving on is safe is what yielding decides, and a
standing ego would otherwise never "meet" the car about to cross in front of it. How the other comes to the ego's
path (:func:`_approach`) sets the rest:

* it **joins** the path going the ego's way (a car entering the ring or cutting in, a ring car leaving across the
  ego's lane): anywhere in the ego's range, footprints within ``MERGE_MARGIN_M`` conflict (the line a car takes
  through a turn is uncertain by a metre: highway-env's heading lags its lane's);
* it **follows** (behind the ego, going its way): it conflicts only where it crosses the ego's path at an angle;
  running into the ego from behind is the follower's to avoid, not the ego's;
* otherwise (on the path ahead, beside it, crossing it): where it moves along the ego's path (within
  ``SAME_DIRECTION_RAD``) it is compared with the ego at its held speed only, so a car ahead on the same curve is
  not a conflict because the ego could speed up into it; within ``MARGIN_M`` it conflicts.

``t_s`` is the first time, within ``HORIZON_S``, that the two footprints (each a row of three circles of the
vehicle's half width along its length, which leave a box's corners out by up to 0.4 m) come that close, None when
they do not; ``gap_m`` is the smallest predicted gap within the ego's reach in the horizon, m. A neighbour that
keeps to its lane stays a lane width apart (2 m between footprints) and does not conflict.

Lane kinds (``extras["lane_kinds"]``: ``{"left": {"kind": ..., "ends_m": ...}, "right": ...}``), one lane width
to either side of the ego: ``lane`` (the ego road's neighbour lane), ``acceleration`` (a lane that ends: the merge's
acceleration lane and the on-ramp; ``ends_m`` is how far ahead it ends), ``oncoming`` (traffic there drives the
other way), ``closed`` (a lane in the ego's direction of another road that a lane change cannot enter, e.g. the
main road beside the on-ramp) or ``none``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from workbench.sim import labels

HORIZON_S = 5.0  # the rule table yields to conflicts within 5 s
STEP_S = 0.1
MARGIN_M = 1.5  # footprints closer than this conflict (1 m, and the box corners the circles leave out)
# A vehicle turning onto the ego's path going its way: its line through the turn is uncertain by a metre
# (highway-env's heading lags its lane's), so footprints closer than this conflict, wherever the ego may be by then.
MERGE_MARGIN_M = 2.5
ON_PATH_M = 2.0  # a vehicle this close to the ego path's centre line (half a lane) is on it
ENTERS_M = 1.0  # a vehicle whose predicted centre comes this close to it turns onto it
SAME_DIRECTION_RAD = math.radians(45)
PATH_STEP_M = 0.5  # path resolution
SAMPLE_STEP_M = 2.0  # lane positions are computed this far apart and interpolated
ASSESSED = ("crossing", "oncoming", "other", "left_lane", "right_lane")
BESIDE_CHECK_M = 10.0  # a lane of another road is beside the ego's when it still is this far ahead


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def lane_path(vehicle: Any, network: Any, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (N×2, world, every ``PATH_STEP_M`` from the vehicle's position) and headings (N, rad) of the path
    ``vehicle`` follows, ``length_m`` long: along its target lane, then its route (highway-env's ``next_lane``
    choice where the route says nothing), switching lanes where highway-env does (half a car length before a
    lane's end); straight on past a road's end or where the network would U-turn into the oncoming lane. An
    offset from the lane's centre (a lane change, a switch onto a lane that does not continue this one) closes
    as highway-env's steering controller closes it: lateral speed ``KP_LATERAL`` × offset, at most 45°."""
    pos = np.asarray(vehicle.position, dtype=float)
    index = getattr(vehicle, "target_lane_index", None) or getattr(vehicle, "lane_index", None)
    n = max(2, int(length_m / PATH_STEP_M) + 1)
    if index is None or length_m <= 0:
        return np.repeat(pos[None], n, 0), np.full(n, float(vehicle.heading))
    lane = network.get_lane(index)
    long, lat = (float(c) for c in lane.local_coordinates(pos))
    speed = max(float(getattr(vehicle, "speed", 0.0)), 1.0)
    kp = float(getattr(vehicle, "KP_LATERAL", 1 / 0.6))
    route = list(getattr(vehicle, "route", None) or [])
    roads = [tuple(r[:2]) for r in route]
    # next_lane drops the route's head once it is the current road; a route that does not pass here says nothing
    route = route[roads.index(tuple(index[:2])):] if tuple(index[:2]) in roads else []
    switch_m = getattr(lane, "VEHICLE_LENGTH", 5.0) / 2
    pts, heads, s = [], [], 0.0
    while s <= length_m:
        if long > lane.length - switch_m:
            nxt = network.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
            nlane = network.get_lane(nxt) if nxt != index else None
            turn = abs(_wrap(nlane.heading_at(0.0) - lane.heading_at(lane.length))) if nlane is not None else math.pi
            if nlane is not None and turn <= math.pi / 2:
                long, lat = (float(c) for c in nlane.local_coordinates(lane.position(long, lat)))
                index, lane = nxt, nlane
                continue
            if long > lane.length:
                break  # the road ends (or would U-turn into the oncoming lane): go straight on
        pts.append(lane.position(long, lat))
        heads.append(lane.heading_at(long))
        step_lat = min(kp * abs(lat) * SAMPLE_STEP_M / speed, SAMPLE_STEP_M * math.sin(math.pi / 4), abs(lat))
        lat -= math.copysign(step_lat, lat)
        s += SAMPLE_STEP_M
        long += SAMPLE_STEP_M
    h = heads[-1] if heads else float(vehicle.heading)
    end = pts[-1] if pts else pos
    while s <= length_m + SAMPLE_STEP_M:
        end = end + SAMPLE_STEP_M * np.array([math.cos(h), math.sin(h)])
        pts.append(end)
        heads.append(h)
        s += SAMPLE_STEP_M
    coarse = np.arange(len(pts)) * SAMPLE_STEP_M
    fine = np.arange(n) * PATH_STEP_M
    xy, hs = np.asarray(pts, dtype=float), np.unwrap(np.asarray(heads, dtype=float))
    # Lanes bend gently (a 20 m roundabout radius): between samples 2 m apart a chord is off the arc by < 3 cm.
    return (np.stack([np.interp(fine, coarse, xy[:, 0]), np.interp(fine, coarse, xy[:, 1])], -1),
            np.interp(fine, coarse, hs))


def _circles(points: np.ndarray, heads: np.ndarray, length: float, width: float) -> np.ndarray:
    """Centres (..., 3, 2) of three circles of radius width / 2 along a footprint of ``length``."""
    off = max(length / 2 - width / 2, 0.0)
    d = np.stack([np.cos(heads), np.sin(heads)], -1)
    return np.stack([points - off * d, points, points + off * d], -2)


def _reach_m(times: np.ndarray, speed: float, cap: float) -> np.ndarray:
    """Distance covered accelerating at the ego's full throttle from ``speed`` up to ``cap`` (m/s)."""
    a = labels.THROTTLE_FULL_MPS2
    cap = max(cap, speed)
    t_cap = (cap - speed) / a
    return np.where(times <= t_cap, speed * times + a * times**2 / 2,
                    speed * t_cap + a * t_cap**2 / 2 + cap * (times - t_cap))


def travel_m(vehicle: Any, times: np.ndarray) -> np.ndarray:
    """Distance ``vehicle`` covers by each of ``times`` (s, from 0, evenly spaced): an IDM car's free-road
    acceleration towards its target speed, clipped to its ``ACC_MAX`` (highway-env's own law, the others ignored;
    a car told to yield has target speed 0 and brakes), else its speed held."""
    crashed = bool(getattr(vehicle, "crashed", False))
    speed = 0.0 if crashed else max(float(getattr(vehicle, "speed", 0.0)), 0.0)
    target = getattr(vehicle, "target_speed", None)
    acc, delta, bound = (getattr(vehicle, k, None) for k in ("COMFORT_ACC_MAX", "DELTA", "ACC_MAX"))
    if crashed or None in (target, acc, delta, bound) or len(times) < 2:
        return speed * times
    out = np.zeros_like(times)
    dt = float(times[1] - times[0])
    v, s = speed, 0.0
    for k in range(1, len(times)):
        a = -float(bound) if target <= 0 else float(acc) * (1.0 - (v / float(target)) ** float(delta))
        v_next = max(v + float(np.clip(a, -bound, bound)) * dt, 0.0)
        s += (v + v_next) / 2 * dt
        v = v_next
        out[k] = s
    return out


def _approach(ego: Any, v: Any, xy: np.ndarray, h: np.ndarray, ego_pts: np.ndarray, ego_heads: np.ndarray) -> str:
    """How ``v`` (predicted centres ``xy``, headings ``h``) comes to the ego's path: ``joins`` (not on it now, it
    turns onto it going the ego's way: its centre comes within ``ENTERS_M`` of the path's centre line heading along
    it, a car entering the ring or cutting in, a ring car leaving across the ego's lane), ``follows`` (behind the
    ego, going its way: a follower gives way, the ego cannot, so only where it crosses the ego's path at an angle
    does it conflict) or ``other`` (on the path ahead going its way, beside it, or crossing it)."""
    pos = np.asarray(v.position, dtype=float)
    fwd = np.array([math.cos(float(ego.heading)), math.sin(float(ego.heading))])
    same_now = math.cos(float(v.heading) - float(ego.heading)) >= math.cos(SAME_DIRECTION_RAD)
    if same_now and float((pos - np.asarray(ego.position, dtype=float)) @ fwd) < -(ego.LENGTH + v.LENGTH) / 2:
        return "follows"
    d_now = np.linalg.norm(ego_pts - pos, axis=-1)
    k = int(np.argmin(d_now))
    if d_now[k] <= ON_PATH_M and math.cos(float(v.heading) - float(ego_heads[k])) >= math.cos(SAME_DIRECTION_RAD):
        return "other"  # already on the ego's path, going its way: the lead (or a car ahead on the curve)
    dist = np.linalg.norm(xy[:, None, :] - ego_pts[None], axis=-1)  # K×N
    t, n = np.unravel_index(int(np.argmin(dist)), dist.shape)
    along = math.cos(float(h[t]) - float(ego_heads[n])) >= math.cos(SAME_DIRECTION_RAD)
    return "joins" if dist[t, n] <= ENTERS_M and along else "other"


def path_conflicts(ego: Any, others: list[tuple[str, Any]], network: Any, speed_limit_mps: float,
                   ) -> dict[str, dict[str, float | None]]:
    """The conflict of each ``(track_id, vehicle)`` of ``others`` with the ego's path (module docstring)."""
    times = np.arange(0.0, HORIZON_S + 1e-9, STEP_S)
    v_ego = max(float(ego.speed), 0.0)
    lo = v_ego * times
    hi = _reach_m(times, v_ego, speed_limit_mps)
    out: dict[str, dict[str, float | None]] = {}
    if not others:
        return out
    ego_pts, ego_heads = lane_path(ego, network, float(hi[-1]) + ego.LENGTH)
    s_path = np.arange(len(ego_pts)) * PATH_STEP_M
    ego_half = ego.LENGTH / 2 - ego.WIDTH / 2  # the ego's end circles sit this far from its centre
    in_range = (s_path[None] >= lo[:, None] - ego_half) & (s_path[None] <= hi[:, None] + ego_half)  # K×N
    held = np.abs(s_path[None] - lo[:, None]) <= ego_half
    for tid, v in others:
        along = travel_m(v, times)
        far = np.linalg.norm(np.asarray(v.position) - np.asarray(ego.position))
        if far > hi[-1] + along[-1] + ego.LENGTH + v.LENGTH:
            out[tid] = {"t_s": None, "gap_m": round(float(far - (ego.LENGTH + v.LENGTH) / 2), 1)}  # out of reach
            continue
        pts, heads = lane_path(v, network, float(along[-1]) + PATH_STEP_M) if along[-1] > 0 else (
            np.asarray(v.position, dtype=float)[None], np.array([float(v.heading)]))
        s_obj = np.arange(len(pts)) * PATH_STEP_M
        at = np.minimum(along, s_obj[-1])
        xy = np.stack([np.interp(at, s_obj, pts[:, 0]), np.interp(at, s_obj, pts[:, 1])], -1)  # K×2
        h = np.interp(at, s_obj, heads)
        centres = _circles(xy, h, float(v.LENGTH), float(v.WIDTH))  # K×3×2
        dist = np.linalg.norm(centres[:, :, None, :] - ego_pts[None, None], axis=-1).min(axis=1)  # K×N
        gap = dist - ego.WIDTH / 2 - float(v.WIDTH) / 2
        how = _approach(ego, v, xy, h, ego_pts, ego_heads)
        if how == "joins":  # onto the ego's path: wherever the ego may be, and with room for the line it takes
            allowed, margin = in_range, MERGE_MARGIN_M
        else:
            same = np.cos(h[:, None] - ego_heads[None]) >= math.cos(SAME_DIRECTION_RAD)
            allowed, margin = np.where(same, held if how == "other" else False, in_range), MARGIN_M
        gaps = np.where(allowed, gap, np.inf).min(axis=1)  # K
        hit = np.nonzero(gaps <= margin)[0]
        best = float(gaps.min())
        out[tid] = {"t_s": round(float(times[hit[0]]), 2) if len(hit) else None,
                    "gap_m": round(best, 2) if math.isfinite(best) else None}
    return out


def route_blocked(ego: Any, standing: list[Any], network: Any, length_m: float) -> bool:
    """Whether a standing vehicle of ``standing`` (crashed or stopped) overlaps the ego's path within
    ``length_m`` ahead, and no lane of the ego's own road lies beside it to go round by: the footprints along
    the route (:func:`lane_path`) touch, so driving on runs into it and waiting does not clear it."""
    if not standing or any(k["kind"] == "lane" for k in lane_kinds(ego, network).values()):
        return False
    pts, heads = lane_path(ego, network, length_m)
    ego_circles = _circles(pts, heads, float(ego.LENGTH), float(ego.WIDTH)).reshape(-1, 2)
    for v in standing:
        centres = _circles(np.asarray(v.position, dtype=float)[None], np.array([float(v.heading)]),
                           float(v.LENGTH), float(v.WIDTH))[0]
        gap = np.linalg.norm(centres[:, None] - ego_circles[None], axis=-1).min() - (ego.WIDTH + v.WIDTH) / 2
        if gap <= 0.0:
            return True
    return False


def _forbidden_run_m(network: Any, index: tuple, long_m: float) -> float:
    """How far ahead of ``long_m`` a forbidden (ending) lane and its forbidden successors end, m."""
    lane = network.get_lane(index)
    total = lane.length - long_m
    for _ in range(8):
        nxt = network.next_lane(index, position=lane.position(lane.length, 0.0))
        if nxt == index or not getattr(network.get_lane(nxt), "forbidden", False):
            break
        index, lane = nxt, network.get_lane(nxt)
        total += lane.length
    return max(total, 0.0)


def _lane_at(network: Any, point: np.ndarray, heading: float, skip: tuple) -> dict[str, Any] | None:
    """The kind of the lane (of any road but ``skip``) under ``point`` that runs along ``heading`` either way,
    the nearest to its centre; None when no lane there does (a junction's turns cross it)."""
    found = None
    for f, tos in network.graph.items():
        for t, lanes in tos.items():
            if (f, t) == skip:
                continue
            for i, other in enumerate(lanes):
                o_long, o_lat = other.local_coordinates(point)
                if abs(o_lat) > other.width_at(o_long) / 2 or not 0.0 <= o_long <= other.length:
                    continue
                dh = abs(_wrap(other.heading_at(o_long) - heading))
                if dh < SAME_DIRECTION_RAD:
                    kind = "acceleration" if getattr(other, "forbidden", False) else "closed"
                elif dh > math.pi - SAME_DIRECTION_RAD:
                    kind = "oncoming"
                else:
                    continue
                if found is None or abs(o_lat) < found[0]:
                    ends = round(_forbidden_run_m(network, (f, t, i), o_long), 1) if kind == "acceleration" else None
                    found = (abs(o_lat), {"kind": kind, "ends_m": ends})
    return found[1] if found else None


def lane_kinds(ego: Any, network: Any) -> dict[str, dict[str, Any]]:
    """What lies one lane width to the left and right of the ego (module docstring). Another road's lane counts
    only when it is still there ``BESIDE_CHECK_M`` further on: a junction's other movements fan out within a few
    metres, a lane beside the ego's runs along it."""
    _from, _to, lane_id = ego.lane_index
    lane = ego.lane
    long_m, _ = lane.local_coordinates(ego.position)
    width = lane.width_at(long_m)
    road = network.graph[_from][_to]
    out = {}
    for side, sign in (("left", -1), ("right", 1)):  # highway-env's lateral axis points right
        nid = lane_id + sign
        if 0 <= nid < len(road):
            if getattr(road[nid], "forbidden", False):
                ends = round(_forbidden_run_m(network, (_from, _to, nid), long_m), 1)
                out[side] = {"kind": "acceleration", "ends_m": ends}
            else:
                out[side] = {"kind": "lane", "ends_m": None}
            continue
        here = _lane_at(network, lane.position(long_m, sign * width), lane.heading_at(long_m), (_from, _to))
        ahead_m = long_m + BESIDE_CHECK_M
        on = _lane_at(network, lane.position(ahead_m, sign * width), lane.heading_at(ahead_m), (_from, _to))
        same = here is not None and on is not None and on["kind"] == here["kind"]
        out[side] = here if same else {"kind": "none", "ends_m": None}
    return out
