"""The rule table's thresholds and predicates: does a row's condition hold on the scene facts?

:mod:`workbench.agent.rules` orders them into the table (its docstring lists every row with its condition) and
writes the reasoning; the checklist styles (:mod:`workbench.agent.checklist`) receive their verdicts. v = ego
speed (m/s); thresholds are :class:`RuleConfig` fields.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from workbench.agent.facts import LaneFacts, ObjectFact, SceneFacts, time_gap_s
from workbench.agent.vocabulary import VRUS


@dataclass
class RuleConfig:
    """Thresholds of the rule table (m/s², s, m, m/s)."""

    stop_brake_mps2: float = 2.0  # an obstacle that needs this much to stop short of it: brake to a stop now
    hold_gap_m: float = 10.0  # this close behind an obstacle the ego stops (or holds)
    evade_min_time_s: float = 1.5  # a lane change around an obstacle needs it at least this far in time
    yield_stop_ttc_s: float = 2.0
    yield_ttc_s: float = 5.0
    overtake_gain_mps: float = 1.0  # 1 m/s and 4 s: teacher-driven highway episodes overtake (and return right)
    overtake_time_gap_s: float = 4.0
    overtake_min_ttc_s: float = 3.0  # a lead reached sooner is braked for: the lateral move alone takes about 2 s
    min_time_gap_s: float = 2.0
    ttc_dc_s: float = 6.0
    # A braking lead that stopping behind needs this much for (SceneFacts.lead_stop_need_mps2) is passed through a
    # free lane: DC takes about 5.6 m/s² off over a decision interval and STOP brakes at 6, so from here braking
    # behind it leaves no margin (a lead braking at the 6 m/s² bound from a short gap)
    evade_brake_need_mps2: float = 5.0
    limit_tolerance_mps: float = 1.0
    clear_time_gap_s: float = 3.0
    clear_ttc_s: float = 10.0
    # After a lane change is decided, no lane change back to the other side for this long: an overtake is not
    # undone by keep_right (or a second overtake) while the overtaken car is still beside or just behind.
    lane_change_hold_s: float = 5.0
    # A lane change under way is carried through, but not at the cost of braking for the vehicle ahead in the lane
    # the ego is now in: with it this close (headway's thresholds) the table's braking decides (the change goes
    # on). A lead that brakes hard right after the change leaves no time for a later start.
    continue_min_time_gap_s: float = 2.0
    continue_min_ttc_s: float = 6.0


@dataclass(frozen=True)
class Manoeuvre:
    """What the ego is already doing, which one frame's facts do not say. The teacher policy
    (``sim.policies.TeacherPolicy``) keeps it from its own decisions and the frame's lane-change state; the
    stateless table (``decide(facts)``, the memory builder's teacher) runs without one."""

    lane_change: int = 0  # -1 / +1: a lane change to the left / right is under way
    lane_change_rule: str = ""  # the traffic rule (vocabulary.TRAFFIC_RULES key) it was decided for
    last_lane_change: int = 0  # the side of the last lane change decided (0: none yet)
    since_lane_change_s: float = math.inf  # seconds since that lane change was decided
    stopping_rule: str = ""  # a STOP is being carried out: the traffic rule it was decided for ("" = none)

    def holds_back(self, action: str, c: RuleConfig) -> bool:
        """A lane change ``action`` back to the side the last one came from, within ``lane_change_hold_s``."""
        side = {"LCL": -1, "LCR": 1}.get(action, 0)
        return side != 0 and side == -self.last_lane_change and self.since_lane_change_s < c.lane_change_hold_s


def brake_before_continuing(f: SceneFacts, c: RuleConfig) -> bool:
    """The vehicle ahead in the ego lane calls for braking (time gap under ``continue_min_time_gap_s`` unless it
    pulls away, or time to collision under ``continue_min_ttc_s``), or a vehicle passes close to the ego within
    ``yield_ttc_s`` (``SceneFacts.conflicts()``: one cutting into the lane the ego moves to): braking comes
    before completing a lane change under way."""
    if f.ego_standing:
        return False
    close = f.nearest_conflict()
    if close is not None and close.conflict_ttc_s <= c.yield_ttc_s:  # a cut-in, a car leaving its lane across
        return True
    o = f.lead
    if o is None:
        return False
    short = time_gap_s(o, f.ego_speed_mps) < c.continue_min_time_gap_s and not pulls_away(o)
    return short or (o.ttc_s is not None and o.ttc_s < c.continue_min_ttc_s)


def _light_need(f: SceneFacts) -> float:
    return f.light.stop_need_mps2 if f.light is not None else 0.0


def red_stop(f: SceneFacts, c: RuleConfig) -> bool:
    if f.light is None or f.light.state in ("green", "stop"):
        return False
    need = _light_need(f)
    if f.light.state == "yellow":
        return c.stop_brake_mps2 <= need <= f.max_brake_mps2
    return need >= c.stop_brake_mps2 or f.ego_standing


def sign_stop(f: SceneFacts, c: RuleConfig) -> bool:
    # Standing at the sign the ego has stopped: it goes on when no other rule holds it (yield, obstacle).
    return (f.light is not None and f.light.state == "stop" and not f.ego_standing
            and _light_need(f) >= c.stop_brake_mps2)


def blocking(f: SceneFacts) -> bool:
    """A vehicle or static obstacle (not a road user) stands ahead in the ego lane."""
    return f.obstacle is not None and f.obstacle.category not in VRUS


def evade(side: str) -> Callable[[SceneFacts, RuleConfig], bool]:
    def when(f: SceneFacts, c: RuleConfig) -> bool:
        if not blocking(f) or not f.lane(side).free or (side == "right" and f.left.free):
            return False
        return f.ego_speed_mps < 1.0 or time_gap_s(f.obstacle, f.ego_speed_mps) >= c.evade_min_time_s
    return when


def obstacle_stop(f: SceneFacts, c: RuleConfig) -> bool:
    if f.obstacle is None:
        return False
    return f.obstacle.gap_m <= c.hold_gap_m or (not f.ego_standing and (f.stop_need_mps2 or 0.0) >= c.stop_brake_mps2)


def nearest_conflict_s(f: SceneFacts) -> float:
    o = f.nearest_conflict()
    return o.conflict_ttc_s if o is not None else math.inf


def yield_stop(f: SceneFacts, c: RuleConfig) -> bool:
    t = nearest_conflict_s(f)
    if f.ego_standing:  # standing: yielding is holding the standstill (STOP), not slowing down
        return t <= c.yield_ttc_s
    return t <= c.yield_stop_ttc_s and f.stop_time_s <= t


def route(side: str) -> Callable[[SceneFacts, RuleConfig], bool]:
    return lambda f, c: f.command == f"CHANGE_LANE_{side.upper()}" and f.lane(side).free


def target_speed_mps(f: SceneFacts) -> float:
    return f.speed_limit_mps if f.speed_limit_mps is not None else f.ego_speed_mps


def lead_slower(f: SceneFacts, c: RuleConfig) -> bool:
    """The lead is at least ``overtake_gain_mps`` slower than ego's target (its speed only; ``slow_lead`` also
    asks for the time gap)."""
    return f.lead is not None and f.lead.speed_mps <= target_speed_mps(f) - c.overtake_gain_mps


def lead_pulling_away(f: SceneFacts) -> bool:
    """The lead gets away from the ego (it is faster, the gap grows), as D says ``pulling away``: overtaking it
    gains nothing, it is not overtaken."""
    return f.lead is not None and f.lead.closing_mps < -0.1


def _slow_near_lead(f: SceneFacts, c: RuleConfig) -> bool:
    o = f.lead
    if o is None or o.stopped or f.ego_standing:
        return False
    return lead_slower(f, c) and time_gap_s(o, f.ego_speed_mps) <= c.overtake_time_gap_s


def slow_lead(f: SceneFacts, c: RuleConfig) -> bool:
    """A lead to overtake: slower than the target, within ``overtake_time_gap_s``, and not pulling away."""
    return _slow_near_lead(f, c) and not lead_pulling_away(f)


def slow_lead_away(f: SceneFacts, c: RuleConfig) -> bool:
    """A lead that would be overtaken (slower than the target, within the time gap) but pulls away."""
    return _slow_near_lead(f, c) and lead_pulling_away(f)


def _better(lf: LaneFacts, f: SceneFacts) -> bool:
    a = lf.ahead
    return a is None or a.speed_mps >= f.lead.speed_mps + 1.0 or a.gap_m >= f.lead.gap_m + 10.0


def no_better_lanes(f: SceneFacts) -> list[str]:
    """The free lanes that are not better than the ego lane (no lead: none)."""
    if f.lead is None:
        return []
    return [side for side in ("left", "right") if f.lane(side).free and not _better(f.lane(side), f)]


def evade_braking(side: str) -> Callable[[SceneFacts, RuleConfig], bool]:
    """The lead brakes so hard that stopping behind it needs ``evade_brake_need_mps2`` or more, and the lane on
    ``side`` is free (the left one first)."""
    def when(f: SceneFacts, c: RuleConfig) -> bool:
        need = f.lead_stop_need_mps2
        if need is None or need < c.evade_brake_need_mps2 or not f.lane(side).free:
            return False
        return side == "left" or not f.left.free
    return when


def overtake(side: str) -> Callable[[SceneFacts, RuleConfig], bool]:
    def when(f: SceneFacts, c: RuleConfig) -> bool:
        if not slow_lead(f, c) or not f.lane(side).free or not _better(f.lane(side), f):
            return False
        if f.lead.ttc_s is not None and f.lead.ttc_s < c.overtake_min_ttc_s:
            return False
        return side == "left" or not (f.left.free and _better(f.left, f))
    return when


def keep_right(f: SceneFacts, c: RuleConfig) -> bool:
    """The right lane is free and no worse: nothing ahead there within ``clear_time_gap_s``, or its vehicle ahead
    is at least ``min_time_gap_s`` away and no slower than the lead (without a lead: than ego's target less
    ``overtake_gain_mps``), so the ego would not have to overtake it again."""
    if not f.right.free or f.ego_standing or f.command in ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"):
        return False
    a, gap_s = f.right.ahead, f.right.ahead_time_gap_s  # D: "(2.5 s away)"
    if a is None or gap_s >= c.clear_time_gap_s:
        return True
    ref = f.lead.speed_mps if f.lead is not None else target_speed_mps(f) - c.overtake_gain_mps
    return a.speed_mps >= ref and gap_s >= c.min_time_gap_s


def pulls_away(o: ObjectFact) -> bool:
    """Pulling away at 1 m/s or more: a short time gap to such a lead does not call for slowing down."""
    return o.closing_mps <= -1.0


def headway(f: SceneFacts, c: RuleConfig) -> bool:
    o = f.lead
    if o is None or f.ego_standing:
        return False
    short = time_gap_s(o, f.ego_speed_mps) < c.min_time_gap_s and not pulls_away(o)
    return short or (o.ttc_s is not None and o.ttc_s < c.ttc_dc_s)


def merging_lane(f: SceneFacts, c: RuleConfig) -> LaneFacts | None:
    """The acceleration lane beside the ego whose vehicle ahead will merge in close ahead of it: the lane ends, so
    its traffic joins the ego's lane, and that vehicle is within ``min_time_gap_s`` (D's ``(X s away)``), nearer
    than the lead and not pulling away at 1 m/s or more. None when there is none or the ego stands."""
    if f.ego_standing:
        return None
    for side in ("right", "left"):
        lf = f.lane(side)
        a = lf.ahead
        if lf.kind != "acceleration" or a is None or lf.ahead_time_gap_s is None:
            continue
        if lf.ahead_time_gap_s < c.min_time_gap_s and not pulls_away(a) and (f.lead is None or a.gap_m < f.lead.gap_m):
            return lf
    return None


def merge_gap(f: SceneFacts, c: RuleConfig) -> bool:
    return merging_lane(f, c) is not None


def over_limit(f: SceneFacts, c: RuleConfig) -> bool:
    return f.speed_limit_mps is not None and f.ego_speed_mps > f.speed_limit_mps + c.limit_tolerance_mps


def clear_ahead(f: SceneFacts, c: RuleConfig) -> bool:
    o = f.lead
    if o is None or f.ego_standing:
        return True
    return time_gap_s(o, f.ego_speed_mps) >= c.clear_time_gap_s and (o.ttc_s is None or o.ttc_s >= c.clear_ttc_s)


def under_limit(f: SceneFacts, c: RuleConfig) -> bool:
    return f.speed_limit_mps is not None and f.ego_speed_mps < f.speed_limit_mps - c.limit_tolerance_mps


def below_limit(f: SceneFacts, c: RuleConfig) -> bool:
    return under_limit(f, c) and clear_ahead(f, c)
