"""Scene facts: the typed, rounded facts of one frame that the slow system's rule table decides from, and the
scene description D that states every one of them.

``facts_from_frame(frame) -> SceneFacts`` reads a schema ``Frame`` (ego frame: x forward, y left, metres,
m/s). ``describe_facts(facts, rng) -> str`` (:mod:`workbench.agent.facts_text`) renders D. The rule table (:mod:`workbench.agent.rules`) and
its reasoning R use only these facts and the *same* formatters (:func:`fmt_m`, :func:`fmt_mps`, ...), so
every number R cites appears verbatim in D. D states the navigation instruction (the route command) but
never the manoeuvre the ego is about to make.

Definitions
-----------
* **gap** (m): bumper to bumper along the ego's x axis, ego length 4.8 m (``EGO_HALF_LENGTH_M``); an object
  whose box overlaps the ego's length is *beside* (gap 0).
* **closing** (m/s): the rate the gap shrinks (ahead: ego vx - object vx; behind: object vx - ego vx).
* **time gap** (s): lead gap / ego speed. **TTC** (s): gap / closing, only while closing (> 0.1 m/s).
* **lead**: the nearest object ahead in the ego lane within ``range_ahead_m`` (any category but traffic
  elements). **obstacle**: the nearest *stationary* one there: a vehicle marked ``vehicle.stopped`` /
  ``vehicle.crashed`` or slower than ``stopped_speed_mps``, a static obstacle (cone, barrier, debris), or a
  pedestrian / cyclist / animal in the lane. ``stop_need_mps2`` = v² / (2 (gap - ``stop_margin_m``)), the
  constant deceleration that stops the ego ``stop_margin_m`` short of it (inf when already that close).
* **adjacent lane** (left / right): ``exists`` (:func:`~workbench.agent.lanes.lane_exists`) from
  ``frame.extras["adjacent_lanes"]`` (``{"left": bool, "right": bool}``, when the source gives it: the simulator
  logs it, leaving out the merge's ending acceleration lane), else from the ego's lane index ``extras["lane_id"]``
  among ``extras["lane_count"]`` lanes of its road (0 = leftmost, as highway-env counts), else True when an object
  is seen in that lane or, for the left lane, when ``lane_id > 0``, else unknown (None).
  ``kind`` (:func:`~workbench.agent.lanes.lane_kind`, from ``extras["lane_kinds"]`` when the source gives it: the
  simulator) names a lane beside the ego that a lane change may not enter: ``acceleration`` (it ends ``ends_m``
  ahead: the merge's acceleration lane and on-ramp), ``oncoming`` (its traffic comes towards the ego: the oncoming
  vehicles on that side are its vehicles) or ``closed`` (another road's lane in the ego's direction). Such a lane
  exists and is never free; D names it and what is in it.
  It is **free** for a lane change when it exists, nothing is beside the ego there, the gap to the vehicle
  ahead in it is >= max(``lc_min_gap_m``, ``lc_front_time_gap_s`` x ego speed) and it is not reached within
  ``lc_ttc_s``, and the gap to the vehicle behind is >= ``lc_min_gap_m`` and the follower does not reach the
  ego within ``lc_ttc_s``, and no vehicle in the lane beyond it (two lanes over, known from the lane index, up to
  ``beyond_lane_m`` to the side) is level with the ego: beside it, less than that front gap ahead or
  ``lc_min_gap_m`` behind (it may move into the same lane at the same moment; ``LaneFacts.beyond``, lane
  ``left_beyond`` / ``right_beyond``, set only when it is what makes the lane not free; in the acceleration lane
  too, where that lane is the main road's far one: merging traffic is what is not already the lane beyond).
* **crossing / oncoming**: vehicles and road users ahead of or level with the ego whose lane relation is crossing /
  oncoming, within ``range_ahead_m``; behind it, when they come close, or crossing within ``traffic_behind_m`` (a
  roundabout's traffic comes round behind the ego; an oncoming car behind has passed). ``conflict_ttc_s`` is when
  one comes close to the ego (``scene.conflict_time``): the source's prediction along the lanes' paths and routes
  when it logs one (``extras["path_conflicts"]``: the simulator), else the constant-velocity time of closest
  approach when it passes within 2.5 m of the ego (``scene.time_to_collision``); None when it does not. An object
  of lane relation ``other``, or of a neighbour lane that is not there (a ring's entry lane), whose predicted path
  meets the ego's is crossing. Every one that comes close is listed, then the nearest others up to 3 crossing and
  2 oncoming. A neighbour lane's vehicle carries the source's predicted ``conflict_ttc_s`` too (one that leaves its
  lane across the ego's path: a cut-in, a ring car taking the exit across the ego's lane; no straight-line test),
  and so does a stopped or crashed one the ego's path runs into: ``SceneFacts.conflicts()`` are all of them; the
  yield rules weigh those ahead of or beside the ego (``SceneFacts.nearest_conflict``).
* **lane change under way** (``lane_change_under_way``): -1 / +1 from the frame's own lane-change state
  (``extras["lane_change"]``, logged by the simulator from the decision until the ego has settled in the new lane),
  else its target lane beside its lane; 0 when the frame logs neither. What the ego is doing, not what it will do.
* **follower**: the nearest vehicle behind in the ego lane within ``range_behind_m``, when it moves (not stopped),
  closes in and either reaches the ego within ``follower_ttc_s`` or is inside its own ``follower_headway_s`` (gap <
  its speed x that: braking hard would leave it no room); None otherwise. Running into the ego from behind is the follower's to avoid
  (:mod:`workbench.sim.highway_paths`): no yield rule weighs it, D states it so that braking is weighed against it.
* **merging traffic**: when the ego's lane ends into a road beside it (``extras["merge_side"]``, ``left`` /
  ``right``: the merge's on-ramp and acceleration lane, logged by the simulator), the vehicles on that side that no
  lane sentence lists (lane relation ``other``, or of a neighbour lane that is not there) within ``merge_window_m``
  ahead or behind, the nearest ``merge_count``, front to back: the traffic the ego merges into (lane ``main_road``).
* **light**: the nearest traffic control ahead: a traffic light with a known state (``red`` / ``yellow`` /
  ``green``), else a stop sign (state ``stop``, obeyed like a red light).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from workbench.agent.facts_lanes import LaneFacts, lane_facts
from workbench.agent.lanes import lane_change_under_way, lane_exists, lane_kind
from workbench.agent.numbers import (  # noqa: F401 (D's formatters, re-exported)
    STANDSTILL_MPS,
    fmt_m,
    fmt_mps,
    fmt_mps2,
    fmt_s,
    stop_need,
    time_gap_s,
)
from workbench.agent.scene import (
    CriticalObjectPolicy,
    light_state,
    motion_of,
    predicted_conflict,
    time_to_collision,
)
from workbench.agent.scene import lane_of as _lane_of
from workbench.agent.vocabulary import CONTROLS, OBSTACLES, VRUS, category_noun
from workbench.logs.schema import NAV_COMMANDS, Frame

EGO_HALF_LENGTH_M = 2.4
MAX_BRAKE_MPS2 = 6.0  # the simulator's (and a car's) emergency deceleration bound
# D states the lead's braking from this much (comfortable braking stays under it; Frame.extras
# ["object_acceleration_mps2"], logged by the simulator), with what stopping behind it needs
LEAD_BRAKING_STATED_MPS2 = 3.0
NAV_TEXT = {"LEFT": "turn left at the next intersection", "RIGHT": "turn right at the next intersection",
            "STRAIGHT": "go straight at the next intersection", "LANE_FOLLOW": "follow the lane",
            "CHANGE_LANE_LEFT": "change to the left lane", "CHANGE_LANE_RIGHT": "change to the right lane"}


@dataclass
class FactsConfig:
    """Ranges and gap-acceptance thresholds of the facts (metres, seconds, m/s)."""

    lane_half_width_m: float = 1.75
    adjacent_lane_m: float = 5.25
    beyond_lane_m: float = 10.5  # the lane two over ends this far to the side (three half lanes past the neighbour's)
    range_ahead_m: float = 60.0
    range_behind_m: float = 30.0
    traffic_behind_m: float = 12.0  # crossing vehicles this close behind are listed (a roundabout's traffic)
    stopped_speed_mps: float = 0.5
    max_brake_mps2: float = MAX_BRAKE_MPS2
    stop_margin_m: float = 2.0
    lc_min_gap_m: float = 8.0
    lc_front_time_gap_s: float = 1.0
    lc_ttc_s: float = 4.0
    follower_ttc_s: float = 5.0  # the yield rules' horizon: a follower reaching the ego this soon is a conflict
    follower_headway_s: float = 2.0  # reflection's follower headway: closer than this, braking gets the ego hit
    merge_window_m: float = 30.0  # main-road vehicles this close ahead or behind are where the ego merges
    merge_count: int = 4


@dataclass
class ObjectFact:
    """One object as the rules see it."""

    track_id: str
    category: str
    noun: str  # "car", "traffic cone", "cyclist"
    lane: str  # ego_lane | left_lane | right_lane | left_beyond | right_beyond | crossing | oncoming | main_road | other
    x_m: float
    y_m: float
    distance_m: float
    gap_m: float  # bumper-to-bumper along x, 0 when beside
    position: str  # ahead | behind | beside
    speed_mps: float  # own speed
    closing_mps: float  # rate the gap shrinks (> 0: closing)
    stopped: bool
    crashed: bool
    conflict_ttc_s: float | None = None  # crossing / oncoming: time of a close approach
    accel_mps2: float | None = None  # own longitudinal acceleration (< 0: braking), where the log has it

    @property
    def ttc_s(self) -> float | None:
        ok = self.closing_mps > 0.1 and self.position != "beside"
        return round(self.gap_m / self.closing_mps, 1) if ok else None

    def phrase(self) -> str:
        """``a crashed car 40 m ahead in the ego lane``: the object as D and R name it."""
        qual = "crashed " if self.crashed else ("stopped " if self.stopped and self.category not in OBSTACLES else "")
        noun = qual + self.noun
        art = "an" if noun[0] in "aeiou" else "a"
        where = "beside ego" if self.position == "beside" else f"{fmt_m(self.gap_m)} {self.position}"
        lane = {"ego_lane": " in the ego lane", "left_lane": " in the left lane", "right_lane": " in the right lane",
                "crossing": " crossing ego's path", "oncoming": " oncoming",
                "main_road": " on the main road", "left_beyond": " two lanes to the left",
                "right_beyond": " two lanes to the right"}.get(self.lane, "")
        side = "" if self.lane != "crossing" else (" from the left" if self.y_m > 0 else " from the right")
        return f"{art} {noun} {where}{lane}{side}"


@dataclass
class LightFact:
    state: str  # red | yellow | green | stop (a stop sign)
    distance_m: float
    stop_need_mps2: float



@dataclass
class SceneFacts:
    ego_speed_mps: float
    speed_limit_mps: float | None
    command: str | None
    stopping_distance_m: float  # at the max_brake_mps2 bound
    max_brake_mps2: float
    stop_margin_m: float
    lead: ObjectFact | None
    obstacle: ObjectFact | None
    stop_need_mps2: float | None  # to stop short of ``obstacle``
    left: LaneFacts
    right: LaneFacts
    crossing: list[ObjectFact] = field(default_factory=list)
    oncoming: list[ObjectFact] = field(default_factory=list)
    stationary: list[ObjectFact] = field(default_factory=list)  # stopped / crashed vehicles in range, any lane
    light: LightFact | None = None
    lane_change_under_way: int = 0  # -1 / +1: the ego is changing lanes to the left / right (module docstring)
    follower: ObjectFact | None = None  # a vehicle closing in from behind in the ego lane (module docstring)
    merge_side: str | None = None  # left | right: the ego's lane ends into the road on that side
    merging: list[ObjectFact] = field(default_factory=list)  # that road's vehicles near the ego

    def named(self) -> list[tuple[str, ObjectFact]]:
        """(role, object) of every object D names (``facts_text.describe_facts``): the neighbour lanes' vehicles
        (of a lane known to exist), crossing and oncoming traffic, the merging traffic, the follower, the other
        stationary vehicles, the lead and an obstacle beyond it."""
        lanes = [(f"{lf.side}_{k}", o) for lf in (self.left, self.right) if lf.exists is True
                 for k in ("beside", "ahead", "behind", "beyond") if (o := getattr(lf, k)) is not None]
        out = lanes + [("crossing", o) for o in self.crossing] + [("oncoming", o) for o in self.oncoming]
        out += [("merging", o) for o in self.merging] + ([("follower", self.follower)] if self.follower else [])
        # a stationary vehicle of a lane that is not there is left out, as the lane sentence leaves it out
        listed = [o for _, o in out] + [self.lead, self.obstacle] + [
            x for lf in (self.left, self.right) for x in (lf.ahead, lf.behind, lf.beside)]
        out += [("stationary", o) for o in self.stationary if all(o is not x for x in listed)]
        out += [("lead", self.lead)] if self.lead is not None else []
        return out + ([("obstacle", self.obstacle)] if self.obstacle is not None and self.obstacle is not self.lead else [])

    def lane(self, side: str) -> LaneFacts:
        return self.left if side == "left" else self.right

    def conflicts(self) -> list[ObjectFact]:
        """Every vehicle D states comes close to the ego: crossing, oncoming, those of the neighbour lanes whose
        path leaves their lane across the ego's, and the other stationary vehicles the ego's path runs into."""
        lanes = [x for lf in (self.left, self.right) for x in (lf.beside, lf.ahead, lf.behind) if x is not None]
        still = [o for role, o in self.named() if role == "stationary"]  # a wreck jutting into the ego's path
        return [o for o in self.crossing + self.oncoming + lanes + still if o.conflict_ttc_s is not None]

    def nearest_conflict(self) -> ObjectFact | None:
        """The vehicle ahead of or beside the ego that passes close to it soonest (:meth:`conflicts`; None: none
        does), the one the yield rows weigh. One closing in from behind (a ring car coming round behind the ego)
        is stated but not yielded to: braking would keep the ego in its way."""
        close = [o for o in self.conflicts() if o.position != "behind"]
        return min(close, key=lambda o: o.conflict_ttc_s) if close else None

    @property
    def ego_standing(self) -> bool:
        """The ego stands (at most ``STANDSTILL_MPS``): rules hold a standstill instead of slowing down."""
        return self.ego_speed_mps <= STANDSTILL_MPS

    @property
    def lead_braking_mps2(self) -> float | None:
        """How hard the moving lead brakes (m/s², > 0), when D states it (at least ``LEAD_BRAKING_STATED_MPS2``)."""
        o = self.lead
        if o is None or o.stopped or o.accel_mps2 is None or -o.accel_mps2 < LEAD_BRAKING_STATED_MPS2:
            return None
        return -o.accel_mps2

    @property
    def lead_stop_need_mps2(self) -> float | None:
        """The constant deceleration (m/s², rounded as D states it) that stops the ego ``stop_margin_m`` behind the
        point where the braking lead stands still, were it to keep braking as hard as now (None: D states no
        braking lead; inf: no room)."""
        b = self.lead_braking_mps2
        if b is None or self.ego_standing:
            return None
        o = self.lead
        return stop_need(self.ego_speed_mps, o.gap_m + o.speed_mps * o.speed_mps / (2 * b), self.stop_margin_m)

    @property
    def stop_time_s(self) -> float:
        """Seconds to a standstill at the ``max_brake_mps2`` bound (rounded as D states it)."""
        return round(self.ego_speed_mps / self.max_brake_mps2, 1)

    def to_dict(self) -> dict:
        return asdict(self)



def _object_fact(o, frame: Frame, cfg: FactsConfig, policy: CriticalObjectPolicy) -> ObjectFact | None:
    if o.box is None:
        return None
    x, y = float(o.box.center[0]), float(o.box.center[1])
    motion, speed = motion_of(o, policy)
    lane = _lane_of(o, motion, policy)
    half = o.box.size[0] / 2
    if x - half > EGO_HALF_LENGTH_M:
        position, gap, closing = "ahead", x - half - EGO_HALF_LENGTH_M, frame.ego.velocity[0] - o.velocity[0]
    elif x + half < -EGO_HALF_LENGTH_M:
        position, gap, closing = "behind", -x - half - EGO_HALF_LENGTH_M, o.velocity[0] - frame.ego.velocity[0]
    else:
        position, gap, closing = "beside", 0.0, 0.0
    attrs = set(o.attributes)
    crashed = "vehicle.crashed" in attrs
    stopped = crashed or "vehicle.stopped" in attrs or speed < cfg.stopped_speed_mps or o.category in OBSTACLES
    assessed, predicted = predicted_conflict(o, frame)
    if lane == "other" and predicted is not None:
        lane = "crossing"  # beyond the neighbour lanes, but its path meets the ego's (a roundabout's curve)
    conflict = None
    if lane in ("crossing", "oncoming"):
        conflict = predicted if assessed else time_to_collision(o, frame, policy)
    elif lane in ("left_lane", "right_lane"):  # one that leaves its lane across the ego's path (a predicted path only)
        conflict = predicted
    # Stored as D states them (gaps in whole metres, speeds and times to 0.1), so the rules decide on D's numbers.
    accel = (frame.extras.get("object_acceleration_mps2") or {}).get(o.track_id)
    return ObjectFact(o.track_id, o.category, category_noun(o.category), lane, round(x, 1), round(y, 1),
                      round(math.hypot(x, y), 1), float(round(max(gap, 0.0))), position, round(speed, 1),
                      round(closing, 1), stopped, crashed, None if conflict is None else round(conflict, 1),
                      None if accel is None else round(float(accel), 1))


def object_fact(o, frame: Frame, cfg: FactsConfig | None = None) -> ObjectFact | None:
    """The :class:`ObjectFact` of one object of ``frame`` (None without a 3-D box)."""
    cfg = cfg or FactsConfig()
    return _object_fact(o, frame, cfg, _policy(cfg))


def _policy(cfg: FactsConfig) -> CriticalObjectPolicy:
    return CriticalObjectPolicy(require_box_2d=False, lane_half_width_m=cfg.lane_half_width_m,
                                adjacent_lane_m=cfg.adjacent_lane_m, stationary_speed_mps=cfg.stopped_speed_mps)


def _follower(objs: list[ObjectFact], cfg: FactsConfig) -> ObjectFact | None:
    """The follower D states (module docstring), or None."""
    behind = [o for o in objs if o.lane == "ego_lane" and o.position == "behind" and o.gap_m <= cfg.range_behind_m]
    o = min(behind, key=lambda o: o.gap_m) if behind else None
    if o is None or o.ttc_s is None or o.stopped:  # not closing in (a queue creeping up behind a standing ego)
        return None
    return o if o.ttc_s <= cfg.follower_ttc_s or o.gap_m < o.speed_mps * cfg.follower_headway_s else None


def _merging(objs: list[ObjectFact], side: str | None, lane: LaneFacts, cfg: FactsConfig) -> list[ObjectFact]:
    """The merging traffic (module docstring) on ``side``, whose neighbour lane is ``lane``; marked ``main_road``."""
    if side is None:
        return []
    unlisted = ("other",) if lane.exists is True else ("other", f"{side}_lane")
    mine = sorted((o for o in objs if o.lane in unlisted and (o.y_m > 0) == (side == "left")
                   and o.category not in OBSTACLES and o.gap_m <= cfg.merge_window_m), key=lambda o: o.distance_m)
    for o in mine[:cfg.merge_count]:
        o.lane = "main_road"
    return sorted(mine[:cfg.merge_count], key=lambda o: -o.x_m)  # front to back: the gaps the ego may merge into


def _traffic(movers: list[ObjectFact], lane: str, count: int) -> list[ObjectFact]:
    """The ``lane`` (crossing | oncoming) vehicles D lists, nearest first: every one that comes close to the ego,
    then the nearest others up to ``count``."""
    mine = sorted((o for o in movers if o.lane == lane), key=lambda o: o.distance_m)
    close = [o for o in mine if o.conflict_ttc_s is not None]
    rest = [o for o in mine if o.conflict_ttc_s is None][:max(0, count - len(close))]
    return sorted(close + rest, key=lambda o: o.distance_m)


def facts_from_frame(frame: Frame, cfg: FactsConfig | None = None) -> SceneFacts:
    """The :class:`SceneFacts` of one frame (see the module docstring for every definition)."""
    cfg = cfg or FactsConfig()
    policy = _policy(cfg)
    v = round(max(float(frame.ego.speed), 0.0), 1)
    objs = [f for f in (_object_fact(o, frame, cfg, policy) for o in frame.objects
                        if o.category not in CONTROLS and o.category != "traffic_sign") if f is not None]
    for side in ("left", "right"):  # beside a lane that is not there: another road's lane (a ring's entry)
        if lane_kind(side, frame.extras)[0] is None and lane_exists(side, frame.extras, False) is False:
            for o in objs:
                if o.lane == f"{side}_lane" and o.conflict_ttc_s is not None:
                    o.lane = "crossing"  # its path meets the ego's: D lists it with the crossing traffic
    in_lane = sorted((o for o in objs if o.lane == "ego_lane" and o.position == "ahead" and o.gap_m <= cfg.range_ahead_m),
                     key=lambda o: o.gap_m)
    lead = in_lane[0] if in_lane else None
    obstacle = next((o for o in in_lane if o.stopped or o.category in VRUS), None)
    limit = frame.extras.get("speed_limit_mps")
    light = None
    controls = [o for o in frame.objects if o.box is not None and 0 < o.box.center[0] <= cfg.range_ahead_m]
    lights = sorted((o for o in controls if o.category == "traffic_light" and light_state(o)), key=lambda o: o.box.center[0])
    signs = sorted((o for o in controls if o.category == "stop_sign"), key=lambda o: o.box.center[0])
    if lights or signs:
        o = (lights or signs)[0]
        d = float(round(max(float(o.box.center[0]) - EGO_HALF_LENGTH_M, 0.0)))
        light = LightFact(light_state(o) if lights else "stop", max(d, 0.0), stop_need(v, d, cfg.stop_margin_m))
    movers = [o for o in objs if o.lane in ("crossing", "oncoming") and o.distance_m <= cfg.range_ahead_m
              and (o.position != "behind" or o.conflict_ttc_s is not None
                   or (o.lane == "crossing" and o.gap_m <= cfg.traffic_behind_m))]
    stationary = sorted((o for o in objs if o.stopped and o.category not in OBSTACLES and o.category not in VRUS
                         and (o.gap_m <= (cfg.range_ahead_m if o.position != "behind" else cfg.range_behind_m))),
                        key=lambda o: (o.position == "behind", o.gap_m))[:3]
    left, right = lane_facts("left", objs, frame, cfg), lane_facts("right", objs, frame, cfg)
    side = frame.extras.get("merge_side") if frame.extras.get("merge_side") in ("left", "right") else None
    return SceneFacts(
        ego_speed_mps=v, speed_limit_mps=round(float(limit), 1) if isinstance(limit, (int, float)) else None,
        command=frame.command if frame.command in NAV_COMMANDS else None,
        stopping_distance_m=float(round(v * v / (2 * cfg.max_brake_mps2))), max_brake_mps2=cfg.max_brake_mps2,
        stop_margin_m=cfg.stop_margin_m, lead=lead, obstacle=obstacle,
        stop_need_mps2=None if obstacle is None else stop_need(v, obstacle.gap_m, cfg.stop_margin_m),
        left=left, right=right,
        crossing=_traffic(movers, "crossing", 3), oncoming=_traffic(movers, "oncoming", 2),
        stationary=stationary, light=light, lane_change_under_way=lane_change_under_way(frame.extras),
        follower=_follower(objs, cfg), merge_side=side, merging=_merging(objs, side, left if side == "left" else right, cfg))
