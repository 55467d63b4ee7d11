"""The slow system's rule table: a meta-action from the scene facts, with a reasoning that cites exactly them.

``decide(facts) -> Decision(action, rule_id, reasoning, traffic_rule)``; ``decide_frame(frame)`` =
``decide(facts_from_frame(frame))``. The reasoning names only facts that the description D
(:func:`workbench.runtime.facts_text.describe_facts`) states, in the same rounding, quotes the traffic rule
(``vocabulary.TRAFFIC_RULES``, the sentences of the fast system's system prompt) and ends in
``Therefore I should <word> (<ACTION>).`` (``ACTION_WORDS``). The answer format stays
``## Reasoning\\n<R>\\n## Decision\\n<ACTION>``.

The table (first match wins; v = ego speed, m/s; thresholds are :class:`RuleConfig` fields; a_stop = the
deceleration that stops the ego ``stop_margin_m`` short of the obstacle, v² / 2(gap - margin)):

====  =====================  ======  ==========================================================================
 #    rule_id                action  fires when
====  =====================  ======  ==========================================================================
 1    red_light_stop         STOP    red light ahead with a_stop >= ``stop_brake_mps2`` (brake to a standstill
                                     now; at v = 0 the ego holds), or a yellow one that can still be stopped for
                                     (a_stop <= the 6 m/s² bound)
 2    red_light_approach     DC      red / yellow light ahead, a_stop below ``stop_brake_mps2``
 2a   stop_sign_stop         STOP    stop sign ahead, ego moving, a_stop >= ``stop_brake_mps2`` (standing at it,
                                     the ego goes on unless a later rule holds it)
 2b   stop_sign_approach     DC      stop sign ahead, ego moving
 3    evade_left             LCL     stationary vehicle / static obstacle ahead in the ego lane, the left lane is
                                     free and the obstacle is at least ``evade_min_time_s`` away (gap / v)
 4    evade_right            LCR     the same through the right lane (left not free)
 5    obstacle_stop          STOP    obstacle (as 3, or a pedestrian / cyclist / animal) in the ego lane with
                                     a_stop >= ``stop_brake_mps2``, or it is within ``hold_gap_m``
 6    obstacle_approach      DC      an obstacle ahead in the ego lane (farther), ego moving
 7    yield_stop             STOP    crossing / oncoming traffic passes close within ``yield_stop_ttc_s`` and the
                                     ego can stop before (D's stopping time v / 6 m/s² <= that time), or, standing
                                     (v <= 0.5), within ``yield_ttc_s`` (it holds the standstill)
 8    yield                  DC      crossing / oncoming traffic passes close within ``yield_ttc_s``
 9    route_left/right       LCL/R   the route command is CHANGE_LANE_LEFT/RIGHT and that lane is free
 10   overtake_left          LCL     the lead is slower than ego's target (the limit, else ego's speed) by
                                     >= ``overtake_gain_mps``, within ``overtake_time_gap_s``, the left lane is free
                                     and better (nothing ahead there, or it is faster than the lead by >= 1 m/s,
                                     or >= 10 m farther)
 11   overtake_right         LCR     the same on the right (left not free)
 12   headway                DC      lead time gap < ``min_time_gap_s`` (2 s) unless it pulls away at > 1 m/s,
                                     or time to collision < ``ttc_dc_s``
 13   over_limit             DC      v > limit + ``limit_tolerance_mps``
 13a  keep_right             LCR     the right lane is free and no worse: nothing ahead there within
                                     ``clear_time_gap_s``, or that vehicle is >= ``min_time_gap_s`` away and no
                                     slower than the lead (no lead: than the target less ``overtake_gain_mps``);
                                     no route lane change asked for; ego moving
 14   route_wait             IDLE    the route command asks for a lane change that is not free
 15   below_limit            AC      v < limit - ``limit_tolerance_mps`` and the way ahead is clear (no lead, or
                                     time gap >= ``clear_time_gap_s`` and no time to collision under ``clear_ttc_s``)
 16   keep                   IDLE    otherwise
====  =====================  ======  ==========================================================================

Every action is reachable (tests/runtime/test_rules.py holds one scene per rule). STOP therefore always means
"come to (or hold) a standstill now", a slowing that does not end in a stop is DC.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from workbench.logs.schema import Frame
from workbench.runtime.checklist import checklist_text
from workbench.runtime.facts import (
    FactsConfig,
    LaneFacts,
    ObjectFact,
    SceneFacts,
    facts_from_frame,
    fmt_m,
    fmt_mps,
    fmt_mps2,
    fmt_s,
    time_gap_s,
)
from workbench.runtime.facts_text import (
    control_name,
    lane_sentence,
    lead_sentence,
    obstacle_sentence,
    stop_time_phrase,
)
from workbench.runtime.vocabulary import ACTION_WORDS, TRAFFIC_RULES, VRUS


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
    min_time_gap_s: float = 2.0
    ttc_dc_s: float = 6.0
    limit_tolerance_mps: float = 1.0
    clear_time_gap_s: float = 3.0
    clear_ttc_s: float = 10.0


@dataclass
class Decision:
    action: str  # one of META_ACTIONS
    rule_id: str  # the row of the table
    reasoning: str  # R, ending in "Therefore I should <word> (<ACTION>)."
    traffic_rule: str  # key of vocabulary.TRAFFIC_RULES quoted in R


@dataclass
class Rule:
    rule_id: str
    action: str
    traffic_rule: str
    when: Callable[[SceneFacts, RuleConfig], bool]
    why: Callable[[SceneFacts, RuleConfig], str]  # the fact sentences R cites (without the rule and the decision)


# ----------------------------------------------------------------------------------------------- predicates

def _light_need(f: SceneFacts) -> float:
    return f.light.stop_need_mps2 if f.light is not None else 0.0


def _red_stop(f: SceneFacts, c: RuleConfig) -> bool:
    if f.light is None or f.light.state in ("green", "stop"):
        return False
    need = _light_need(f)
    if f.light.state == "yellow":
        return c.stop_brake_mps2 <= need <= f.max_brake_mps2
    return need >= c.stop_brake_mps2 or f.ego_standing


def _sign_stop(f: SceneFacts, c: RuleConfig) -> bool:
    # Standing at the sign the ego has stopped: it goes on when no other rule holds it (yield, obstacle).
    return (f.light is not None and f.light.state == "stop" and not f.ego_standing
            and _light_need(f) >= c.stop_brake_mps2)


def _blocking(f: SceneFacts) -> bool:
    """A vehicle or static obstacle (not a road user) stands ahead in the ego lane."""
    return f.obstacle is not None and f.obstacle.category not in VRUS


def _evade(side: str) -> Callable[[SceneFacts, RuleConfig], bool]:
    def when(f: SceneFacts, c: RuleConfig) -> bool:
        if not _blocking(f) or not f.lane(side).free or (side == "right" and f.left.free):
            return False
        return f.ego_speed_mps < 1.0 or time_gap_s(f.obstacle, f.ego_speed_mps) >= c.evade_min_time_s
    return when


def _obstacle_stop(f: SceneFacts, c: RuleConfig) -> bool:
    if f.obstacle is None:
        return False
    return f.obstacle.gap_m <= c.hold_gap_m or (not f.ego_standing and (f.stop_need_mps2 or 0.0) >= c.stop_brake_mps2)


def _conflict(f: SceneFacts) -> float:
    o = f.nearest_conflict()
    return o.conflict_ttc_s if o is not None else math.inf


def _yield_stop(f: SceneFacts, c: RuleConfig) -> bool:
    t = _conflict(f)
    if f.ego_standing:  # standing: yielding is holding the standstill (STOP), not slowing down
        return t <= c.yield_ttc_s
    return t <= c.yield_stop_ttc_s and f.stop_time_s <= t


def _route(side: str) -> Callable[[SceneFacts, RuleConfig], bool]:
    return lambda f, c: f.command == f"CHANGE_LANE_{side.upper()}" and f.lane(side).free


def _target(f: SceneFacts) -> float:
    return f.speed_limit_mps if f.speed_limit_mps is not None else f.ego_speed_mps


def _lead_slower(f: SceneFacts, c: RuleConfig) -> bool:
    """The lead is at least ``overtake_gain_mps`` slower than ego's target (its speed only; ``_slow_lead`` also
    asks for the time gap)."""
    return f.lead is not None and f.lead.speed_mps <= _target(f) - c.overtake_gain_mps


def _slow_lead(f: SceneFacts, c: RuleConfig) -> bool:
    o = f.lead
    if o is None or o.stopped or f.ego_standing:
        return False
    return _lead_slower(f, c) and time_gap_s(o, f.ego_speed_mps) <= c.overtake_time_gap_s


def _better(lf: LaneFacts, f: SceneFacts) -> bool:
    a = lf.ahead
    return a is None or a.speed_mps >= f.lead.speed_mps + 1.0 or a.gap_m >= f.lead.gap_m + 10.0


def _no_better(f: SceneFacts) -> list[str]:
    """The free lanes that are not better than the ego lane (no lead: none)."""
    if f.lead is None:
        return []
    return [side for side in ("left", "right") if f.lane(side).free and not _better(f.lane(side), f)]


def _overtake(side: str) -> Callable[[SceneFacts, RuleConfig], bool]:
    def when(f: SceneFacts, c: RuleConfig) -> bool:
        if not _slow_lead(f, c) or not f.lane(side).free or not _better(f.lane(side), f):
            return False
        return side == "left" or not (f.left.free and _better(f.left, f))
    return when


def _keep_right(f: SceneFacts, c: RuleConfig) -> bool:
    """The right lane is free and no worse: nothing ahead there within ``clear_time_gap_s``, or its vehicle ahead
    is at least ``min_time_gap_s`` away and no slower than the lead (without a lead: than ego's target less
    ``overtake_gain_mps``), so the ego would not have to overtake it again."""
    if not f.right.free or f.ego_standing or f.command in ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"):
        return False
    a, gap_s = f.right.ahead, f.right.ahead_time_gap_s  # D: "(2.5 s away)"
    if a is None or gap_s >= c.clear_time_gap_s:
        return True
    ref = f.lead.speed_mps if f.lead is not None else _target(f) - c.overtake_gain_mps
    return a.speed_mps >= ref and gap_s >= c.min_time_gap_s


def _pulls_away(o: ObjectFact) -> bool:
    """Pulling away at 1 m/s or more: a short time gap to such a lead does not call for slowing down."""
    return o.closing_mps <= -1.0


def _headway(f: SceneFacts, c: RuleConfig) -> bool:
    o = f.lead
    if o is None or f.ego_standing:
        return False
    short = time_gap_s(o, f.ego_speed_mps) < c.min_time_gap_s and not _pulls_away(o)
    return short or (o.ttc_s is not None and o.ttc_s < c.ttc_dc_s)


def _over(f: SceneFacts, c: RuleConfig) -> bool:
    return f.speed_limit_mps is not None and f.ego_speed_mps > f.speed_limit_mps + c.limit_tolerance_mps


def _clear(f: SceneFacts, c: RuleConfig) -> bool:
    o = f.lead
    if o is None or f.ego_standing:
        return True
    return time_gap_s(o, f.ego_speed_mps) >= c.clear_time_gap_s and (o.ttc_s is None or o.ttc_s >= c.clear_ttc_s)


def _under_limit(f: SceneFacts, c: RuleConfig) -> bool:
    return f.speed_limit_mps is not None and f.ego_speed_mps < f.speed_limit_mps - c.limit_tolerance_mps


def _below(f: SceneFacts, c: RuleConfig) -> bool:
    return _under_limit(f, c) and _clear(f, c)


# ----------------------------------------------------------------------------------------------- reasonings

def _speed(f: SceneFacts) -> str:
    lim = (f"the speed limit is {fmt_mps(f.speed_limit_mps)}" if f.speed_limit_mps is not None
           else "no speed limit is known")
    return f"I drive at {fmt_mps(f.ego_speed_mps)} and {lim}."


def _lead_text(f: SceneFacts) -> str:
    return "The ego lane is clear ahead within range." if f.lead is None else f"The lead vehicle is {lead_sentence(f)}."


def _light_text(f: SceneFacts, c: RuleConfig) -> str:
    lf = f.light
    head = f"{control_name(lf)[0].upper()}{control_name(lf)[1:]} is {fmt_m(lf.distance_m)} ahead"
    if f.ego_speed_mps <= 0.05:
        return f"{head} and I am standing still."
    return f"{head}; stopping {fmt_m(f.stop_margin_m)} short of it needs {fmt_mps2(lf.stop_need_mps2)}."


def _obstacle_text(f: SceneFacts, c: RuleConfig) -> str:
    return f"In my way is {obstacle_sentence(f)}. {_speed(f)}"


def _evade_text(side: str) -> Callable[[SceneFacts, RuleConfig], str]:
    def why(f: SceneFacts, c: RuleConfig) -> str:
        return f"{_obstacle_text(f, c)} {lane_sentence(f, side)}"
    return why


def _stop_text(f: SceneFacts, c: RuleConfig) -> str:
    if f.ego_standing:
        return f"In my way is {obstacle_sentence(f)}. I stand close behind it and hold."
    if f.obstacle.gap_m <= c.hold_gap_m:
        return f"{_obstacle_text(f, c)} I am close behind it and stop."
    lanes = " ".join(lane_sentence(f, side) for side in ("left", "right")) if _blocking(f) else ""
    return f"{_obstacle_text(f, c)} {lanes} I must brake to a standstill now."


def _conflict_text(f: SceneFacts, c: RuleConfig) -> str:
    o = f.nearest_conflict()
    return (f"{o.phrase()[0].upper()}{o.phrase()[1:]}, at {fmt_mps(o.speed_mps)}, passes close to me in "
            f"{fmt_s(o.conflict_ttc_s)}; {stop_time_phrase(f)}. {_speed(f)}")


def _route_text(side: str) -> Callable[[SceneFacts, RuleConfig], str]:
    return lambda f, c: f"The navigation asks me to change to the {side} lane. {lane_sentence(f, side)}"


def _overtake_text(side: str) -> Callable[[SceneFacts, RuleConfig], str]:
    def why(f: SceneFacts, c: RuleConfig) -> str:
        other = "" if side == "left" else f" {lane_sentence(f, 'left')}"
        return (f"{_lead_text(f)} It is slower than my {fmt_mps(_target(f))} target. {_speed(f)} "
                f"{lane_sentence(f, side)}{other}")
    return why


def _keep_right_text(f: SceneFacts, c: RuleConfig) -> str:
    return f"{_lead_text(f)} {_speed(f)} {lane_sentence(f, 'right')}"


def _headway_text(f: SceneFacts, c: RuleConfig) -> str:
    # a slow lead this close is not overtaken because no lane is free and better: D's lane sentences say why
    lanes = " ".join(lane_sentence(f, side) for side in ("left", "right")) if _slow_lead(f, c) else ""
    return f"{_lead_text(f)} {_speed(f)}" + (f" {lanes}" if lanes else "")


def _over_text(f: SceneFacts, c: RuleConfig) -> str:
    return f"{_speed(f)} I am over the limit."


def _wait_text(f: SceneFacts, c: RuleConfig) -> str:
    side = "left" if f.command == "CHANGE_LANE_LEFT" else "right"
    return f"The navigation asks me to change to the {side} lane. {lane_sentence(f, side)} I wait for a gap."


def _below_text(f: SceneFacts, c: RuleConfig) -> str:
    return f"{_lead_text(f)} {_speed(f)}"


def _keep_text(f: SceneFacts, c: RuleConfig) -> str:
    if f.lead is not None:
        return f"{_lead_text(f)} {_speed(f)} The gap is safe and I keep it."
    return f"{_lead_text(f)} {_speed(f)}"


#: The ordered rule table (see the module docstring).
TABLE: tuple[Rule, ...] = (
    Rule("red_light_stop", "STOP", "red_light", _red_stop, lambda f, c: f"{_light_text(f, c)} {_speed(f)}"),
    Rule("red_light_approach", "DC", "red_light",
         lambda f, c: f.light is not None and f.light.state in ("red", "yellow") and not f.ego_standing,
         lambda f, c: f"{_light_text(f, c)} {_speed(f)}"),
    Rule("stop_sign_stop", "STOP", "stop_sign", _sign_stop, lambda f, c: f"{_light_text(f, c)} {_speed(f)}"),
    Rule("stop_sign_approach", "DC", "stop_sign",
         lambda f, c: f.light is not None and f.light.state == "stop" and not f.ego_standing,
         lambda f, c: f"{_light_text(f, c)} {_speed(f)}"),
    Rule("evade_left", "LCL", "obstacle", _evade("left"), _evade_text("left")),
    Rule("evade_right", "LCR", "obstacle", _evade("right"), _evade_text("right")),
    Rule("obstacle_stop", "STOP", "obstacle", _obstacle_stop, _stop_text),
    Rule("obstacle_approach", "DC", "obstacle", lambda f, c: f.obstacle is not None and not f.ego_standing,
         lambda f, c: f"{_obstacle_text(f, c)} I slow down before it."),
    Rule("yield_stop", "STOP", "yield_crossing", _yield_stop, _conflict_text),
    Rule("yield", "DC", "yield_crossing", lambda f, c: _conflict(f) <= c.yield_ttc_s, _conflict_text),
    Rule("route_left", "LCL", "route_lane_change", _route("left"), _route_text("left")),
    Rule("route_right", "LCR", "route_lane_change", _route("right"), _route_text("right")),
    Rule("overtake_left", "LCL", "overtake", _overtake("left"), _overtake_text("left")),
    Rule("overtake_right", "LCR", "overtake", _overtake("right"), _overtake_text("right")),
    Rule("headway", "DC", "safe_gap", _headway, _headway_text),
    Rule("over_limit", "DC", "speed_limit", _over, _over_text),
    Rule("keep_right", "LCR", "keep_right", _keep_right, _keep_right_text),
    Rule("route_wait", "IDLE", "safe_lane_change",
         lambda f, c: f.command in ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"), _wait_text),
    Rule("below_limit", "AC", "speed_limit", _below, _below_text),
    Rule("keep", "IDLE", "keep_lane", lambda f, c: True, _keep_text),
)
RULE_IDS: tuple[str, ...] = tuple(r.rule_id for r in TABLE)


#: One feature per rule row but the last (``keep`` always fires): does its condition hold? What a classifier of
#: S from the facts needs to mirror the table's compound predicates (builders.memory.quality).
PREDICATE_FEATURES: tuple[str, ...] = tuple(f"when_{r.rule_id}" for r in TABLE[:-1])


def predicate_vector(facts: SceneFacts, cfg: RuleConfig | None = None) -> list[float]:
    """1.0 / 0.0 per :data:`PREDICATE_FEATURES`: each row's condition on these facts, whichever row decides."""
    cfg = cfg or RuleConfig()
    return [float(bool(r.when(facts, cfg))) for r in TABLE[:-1]]


REASONING_STYLES = ("cited", "checklist", "quoted", "quoted_first", "stepwise", "stepwise_quoted", "verdicts")


def decide(facts: SceneFacts, cfg: RuleConfig | None = None, reasoning: str = "cited") -> Decision:
    """The first rule of :data:`TABLE` that fires, with its reasoning: ``cited`` (the deciding rule's facts) or
    ``checklist`` (every check up to the deciding one, each with its verdict: :mod:`workbench.runtime.checklist`)
    or ``quoted`` (the checklist citing D's own phrases), ``quoted_first`` (those phrases, then each verdict),
    ``stepwise`` (quoted_first, the lead's numbers each against its threshold) or ``verdicts`` (the verdicts alone)."""
    if reasoning not in REASONING_STYLES:
        raise ValueError(f"reasoning {reasoning!r} is not one of {REASONING_STYLES}")
    cfg = cfg or RuleConfig()
    for rule in TABLE:
        if rule.when(facts, cfg):
            if reasoning != "cited":  # a checklist style
                holds = {"clear": _clear(facts, cfg), "below": _under_limit(facts, cfg),
                         "slow_lead": _slow_lead(facts, cfg), "no_better": _no_better(facts), "cfg": cfg,
                         "lead_slower": _lead_slower(facts, cfg),
                         "pulls_away": facts.lead is not None and _pulls_away(facts.lead)}
                why = checklist_text(facts, rule.rule_id, holds, style=reasoning)
            else:
                why = " ".join(rule.why(facts, cfg).split())
            text = f"{why} Rule: {TRAFFIC_RULES[rule.traffic_rule]} Therefore I should {ACTION_WORDS[rule.action]} ({rule.action})."
            return Decision(rule.action, rule.rule_id, text, rule.traffic_rule)
    raise AssertionError("the last rule always fires")


def decide_frame(frame: Frame, cfg: RuleConfig | None = None, facts_cfg: FactsConfig | None = None) -> Decision:
    return decide(facts_from_frame(frame, facts_cfg), cfg)


__all__ = ["PREDICATE_FEATURES", "REASONING_STYLES", "RULE_IDS", "TABLE", "Decision", "Rule", "RuleConfig", "decide",
           "decide_frame", "predicate_vector"]
