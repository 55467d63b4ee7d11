"""The slow system's rule table: a meta-action from the scene facts, with a reasoning that cites exactly them.

``decide(facts) -> Decision(action, rule_id, reasoning, traffic_rule)``; ``decide_frame(frame)`` =
``decide(facts_from_frame(frame))``. The reasoning names only facts that the description D
(:func:`workbench.agent.facts_text.describe_facts`) states, in the same rounding, quotes the traffic rule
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
                                     (rows 7-8: also a neighbour lane's vehicle that leaves its lane across the
                                     ego's path, ``SceneFacts.conflicts()``; not one behind the ego, which
                                     braking would not get out of the way of: ``nearest_conflict``)
 9    route_left/right       LCL/R   the route command is CHANGE_LANE_LEFT/RIGHT and that lane is free
 9a   evade_braking_left/r.  LCL/R   the lead brakes (D states it from 3 m/s²) so hard that stopping
                                     ``stop_margin_m`` behind where it stops needs >= ``evade_brake_need_mps2``,
                                     and that lane is free (the left first); within the lane-change hold too:
                                     braking would not be enough
 10   overtake_left          LCL     the lead is slower than ego's target (the limit, else ego's speed) by
                                     >= ``overtake_gain_mps``, within ``overtake_time_gap_s``, not reached within
                                     ``overtake_min_ttc_s`` (sooner: the headway row brakes), the left lane is
                                     free and better (nothing ahead there, or it is faster than the lead by >= 1
                                     m/s, or >= 10 m farther)
 11   overtake_right         LCR     the same on the right (left not free)
 12   headway                DC      lead time gap < ``min_time_gap_s`` (2 s) unless it pulls away at > 1 m/s,
                                     or time to collision < ``ttc_dc_s``
 12a  merge_gap              DC      a vehicle ahead in an acceleration lane beside (the lane ends: it merges in)
                                     is within ``min_time_gap_s``, nearer than the lead, not pulling away at
                                     >= 1 m/s: the ego makes room for it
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

Every action is reachable (tests/agent/test_rules.py holds one scene per rule). STOP therefore always means
"come to (or hold) a standstill now", a slowing that does not end in a stop is DC.

A lead that is pulling away (D's ``pulling away``: it is faster than the ego, the gap grows) is never overtaken:
overtaking gains nothing on it (rows 10-11 need ``slow_lead``, which excludes it).

Manoeuvres under way (``decide(facts, manoeuvre=Manoeuvre(...))``; the teacher policy passes what it is doing,
the stateless table of the memory builder passes nothing and carries through the lane change D states is under
way, ``SceneFacts.lane_change_under_way``, so S follows from D on those frames too):

* **continue_left / continue_right** (LCL / LCR): a lane change under way is carried through: no new decision
  until the ego has settled in the new lane (what ``sim.labels`` labels LCL / LCR), unless the table asks for a
  STOP; when the vehicle ahead calls for braking (time gap under ``continue_min_time_gap_s`` unless it pulls
  away, or time to collision under ``continue_min_ttc_s``: the headway row's thresholds), or a vehicle passes
  close within ``yield_ttc_s`` (a cut-in into the lane the ego moves to: the yield rows), the table without its
  lane-change rows decides instead (it brakes; the lane change goes on, as DC keeps the target lane). The decision says the change is continuing, so it is what is
  executed (``sim.ego.EgoVehicle.decide`` keeps the target lane on a repeated LCL / LCR).
* **continue_stop** (STOP): a STOP is carried through to a standstill, whatever the table says meanwhile, so a
  STOP decision stops (a brake that is let go half way is a DC).
* **hold** (no row of its own): within ``lane_change_hold_s`` of a lane change, no rule changes lanes back to
  the side it came from; the next rule that fires decides, and R says why the lane is kept.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from workbench.agent.checklist import MANOEUVRE_LABEL, checklist_text, lane_word
from workbench.agent.facts import (
    FactsConfig,
    SceneFacts,
    facts_from_frame,
    fmt_m,
    fmt_mps,
    fmt_mps2,
    fmt_s,
)
from workbench.agent.facts_text import (
    control_name,
    lane_sentence,
    lead_sentence,
    obstacle_sentence,
    stop_time_phrase,
)
from workbench.agent.rule_predicates import (
    Manoeuvre,
    RuleConfig,
    below_limit,
    blocking,
    brake_before_continuing,
    clear_ahead,
    evade,
    evade_braking,
    headway,
    keep_right,
    lead_slower,
    merge_gap,
    merging_lane,
    nearest_conflict_s,
    no_better_lanes,
    obstacle_stop,
    over_limit,
    overtake,
    pulls_away,
    red_stop,
    route,
    sign_stop,
    slow_lead,
    slow_lead_away,
    target_speed_mps,
    under_limit,
    yield_stop,
)
from workbench.agent.vocabulary import ACTION_WORDS, TRAFFIC_RULES
from workbench.logs.schema import Frame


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
    lanes = " ".join(lane_sentence(f, side) for side in ("left", "right")) if blocking(f) else ""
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
        return (f"{_lead_text(f)} It is slower than my {fmt_mps(target_speed_mps(f))} target. {_speed(f)} "
                f"{lane_sentence(f, side)}{other}")
    return why


def _keep_right_text(f: SceneFacts, c: RuleConfig) -> str:
    return f"{_lead_text(f)} {_speed(f)} {lane_sentence(f, 'right')}"


def _headway_text(f: SceneFacts, c: RuleConfig) -> str:
    # a slow lead this close is not overtaken because no lane is free and better: D's lane sentences say why
    lanes = " ".join(lane_sentence(f, side) for side in ("left", "right")) if slow_lead(f, c) else ""
    return f"{_lead_text(f)} {_speed(f)}" + (f" {lanes}" if lanes else "")


def _evade_braking_text(side: str) -> Callable[[SceneFacts, RuleConfig], str]:
    def why(f: SceneFacts, c: RuleConfig) -> str:
        return f"{_lead_text(f)} {_speed(f)} Braking behind it is not enough. {lane_sentence(f, side)}"
    return why


def _merge_text(f: SceneFacts, c: RuleConfig) -> str:
    lf = merging_lane(f, c)
    return (f"{lane_sentence(f, lf.side)} Its vehicle ahead merges into my lane before the lane ends, "
            f"{fmt_s(lf.ahead_time_gap_s)} ahead of me. {_speed(f)}")


def _over_text(f: SceneFacts, c: RuleConfig) -> str:
    return f"{_speed(f)} I am over the limit."


def _wait_text(f: SceneFacts, c: RuleConfig) -> str:
    side = "left" if f.command == "CHANGE_LANE_LEFT" else "right"
    return f"The navigation asks me to change to the {side} lane. {lane_sentence(f, side)} I wait for a gap."


def _below_text(f: SceneFacts, c: RuleConfig) -> str:
    return f"{_lead_text(f)} {_speed(f)}"


def _keep_text(f: SceneFacts, c: RuleConfig) -> str:
    if f.lead is not None:
        away = " It pulls away, so I do not overtake it." if slow_lead_away(f, c) else ""
        return f"{_lead_text(f)} {_speed(f)} The gap is safe and I keep it.{away}"
    return f"{_lead_text(f)} {_speed(f)}"


#: The ordered rule table (see the module docstring).
TABLE: tuple[Rule, ...] = (
    Rule("red_light_stop", "STOP", "red_light", red_stop, lambda f, c: f"{_light_text(f, c)} {_speed(f)}"),
    Rule("red_light_approach", "DC", "red_light",
         lambda f, c: f.light is not None and f.light.state in ("red", "yellow") and not f.ego_standing,
         lambda f, c: f"{_light_text(f, c)} {_speed(f)}"),
    Rule("stop_sign_stop", "STOP", "stop_sign", sign_stop, lambda f, c: f"{_light_text(f, c)} {_speed(f)}"),
    Rule("stop_sign_approach", "DC", "stop_sign",
         lambda f, c: f.light is not None and f.light.state == "stop" and not f.ego_standing,
         lambda f, c: f"{_light_text(f, c)} {_speed(f)}"),
    Rule("evade_left", "LCL", "obstacle", evade("left"), _evade_text("left")),
    Rule("evade_right", "LCR", "obstacle", evade("right"), _evade_text("right")),
    Rule("obstacle_stop", "STOP", "obstacle", obstacle_stop, _stop_text),
    Rule("obstacle_approach", "DC", "obstacle", lambda f, c: f.obstacle is not None and not f.ego_standing,
         lambda f, c: f"{_obstacle_text(f, c)} I slow down before it."),
    Rule("yield_stop", "STOP", "yield_crossing", yield_stop, _conflict_text),
    Rule("yield", "DC", "yield_crossing", lambda f, c: nearest_conflict_s(f) <= c.yield_ttc_s, _conflict_text),
    Rule("route_left", "LCL", "route_lane_change", route("left"), _route_text("left")),
    Rule("route_right", "LCR", "route_lane_change", route("right"), _route_text("right")),
    Rule("evade_braking_left", "LCL", "safe_gap", evade_braking("left"), _evade_braking_text("left")),
    Rule("evade_braking_right", "LCR", "safe_gap", evade_braking("right"), _evade_braking_text("right")),
    Rule("overtake_left", "LCL", "overtake", overtake("left"), _overtake_text("left")),
    Rule("overtake_right", "LCR", "overtake", overtake("right"), _overtake_text("right")),
    Rule("headway", "DC", "safe_gap", headway, _headway_text),
    Rule("merge_gap", "DC", "safe_gap", merge_gap, _merge_text),
    Rule("over_limit", "DC", "speed_limit", over_limit, _over_text),
    Rule("keep_right", "LCR", "keep_right", keep_right, _keep_right_text),
    Rule("route_wait", "IDLE", "safe_lane_change",
         lambda f, c: f.command in ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"), _wait_text),
    Rule("below_limit", "AC", "speed_limit", below_limit, _below_text),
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


SIDE_WORDS = {-1: "left", 1: "right"}
#: The rows that pass a lead braking too hard to stop behind: not held back by the lane-change hold time.
EVADE_IDS = ("evade_braking_left", "evade_braking_right")
#: The manoeuvre rows: what the ego is doing is carried through (module docstring).
CONTINUE_IDS = ("continue_left", "continue_right", "continue_stop")


def _holds(facts: SceneFacts, cfg: RuleConfig) -> dict:
    """The table's predicates a checklist R states (``checklist.checklist_text``'s ``holds``)."""
    return {"clear": clear_ahead(facts, cfg), "below": under_limit(facts, cfg), "slow_lead": slow_lead(facts, cfg),
            "no_better": no_better_lanes(facts), "cfg": cfg, "lead_slower": lead_slower(facts, cfg),
            "pulls_away": facts.lead is not None and pulls_away(facts.lead),
            "away": slow_lead_away(facts, cfg)}


def _decision(rule_id: str, action: str, traffic_rule: str, why: str) -> Decision:
    text = f"{why} Rule: {TRAFFIC_RULES[traffic_rule]} Therefore I should {ACTION_WORDS[action]} ({action})."
    return Decision(action, rule_id, text, traffic_rule)


def _lanes(facts: SceneFacts) -> str:
    return f"Lanes: left {lane_word(facts.left)}, right {lane_word(facts.right)}."


def _continued(facts: SceneFacts, m: Manoeuvre, cited: bool) -> Decision | None:
    """The manoeuvre row that carries on what the ego is doing, or None (nothing under way)."""
    if m.stopping_rule and not facts.ego_standing:
        why = "I am braking to a standstill and complete the stop."
        return _decision("continue_stop", "STOP", m.stopping_rule,
                         why if cited else f"{_lanes(facts)} {MANOEUVRE_LABEL}: I am stopping, I complete the stop.")
    if m.lane_change:
        side = SIDE_WORDS[m.lane_change]
        action = "LCL" if m.lane_change < 0 else "LCR"
        why = f"I am changing to the {side} lane and complete the change."
        return _decision(f"continue_{side}", action, m.lane_change_rule or "safe_lane_change",
                         why if cited else f"{_lanes(facts)} {MANOEUVRE_LABEL}: I am changing to the {side} lane, "
                                           "I complete the change.")
    return None


def _walk(facts: SceneFacts, cfg: RuleConfig, reasoning: str, m: Manoeuvre | None, lane_changes: bool = True) -> Decision:
    """The first row of the table that fires (its lane-change rows only with ``lane_changes``), the rows that
    would change lanes back within the hold time passed over."""
    held = []  # lane changes back within the hold time, passed over
    for rule in TABLE:
        if not rule.when(facts, cfg):
            continue
        if rule.action in ("LCL", "LCR") and not lane_changes:
            continue
        if m is not None and rule.rule_id not in EVADE_IDS and m.holds_back(rule.action, cfg):
            held.append(rule.action)
            continue
        if reasoning != "cited":  # a checklist style
            why = checklist_text(facts, rule.rule_id, _holds(facts, cfg), style=reasoning)
        else:
            why = " ".join(rule.why(facts, cfg).split())
        if held:  # why the lane change the table asks for is not made
            side = SIDE_WORDS[m.last_lane_change]
            if reasoning == "cited":
                why = f"I have just changed to the {side} lane and do not change back yet. {why}"
            else:  # a check of its own, right after the lanes
                lanes, rest = why.split(". ", 1)
                why = f"{lanes}. {MANOEUVRE_LABEL}: I have just changed to the {side} lane, I do not change back yet. {rest}"
        return _decision(rule.rule_id, rule.action, rule.traffic_rule, why)
    raise AssertionError("the last rule always fires")


def decide(facts: SceneFacts, cfg: RuleConfig | None = None, reasoning: str = "cited",
           manoeuvre: Manoeuvre | None = None) -> Decision:
    """The first rule of :data:`TABLE` that fires, with its reasoning: ``cited`` (the deciding rule's facts) or
    ``checklist`` (every check up to the deciding one, each with its verdict: :mod:`workbench.agent.checklist`)
    or ``quoted`` (the checklist citing D's own phrases), ``quoted_first`` (those phrases, then each verdict),
    ``stepwise`` (quoted_first, the lead's numbers each against its threshold) or ``verdicts`` (the verdicts alone).

    ``manoeuvre``: what the ego is already doing (the teacher policy's; module docstring): a lane change or a
    STOP under way is carried through, and no lane change goes back within the hold time."""
    if reasoning not in REASONING_STYLES:
        raise ValueError(f"reasoning {reasoning!r} is not one of {REASONING_STYLES}")
    cfg = cfg or RuleConfig()
    if manoeuvre is None and facts.lane_change_under_way:  # D says a lane change is under way: it is carried through
        manoeuvre = Manoeuvre(lane_change=facts.lane_change_under_way)
    first = _walk(facts, cfg, reasoning, manoeuvre)
    if manoeuvre is None or first.action == "STOP":
        return first
    if manoeuvre.lane_change and not manoeuvre.stopping_rule and brake_before_continuing(facts, cfg):
        return _walk(facts, cfg, reasoning, manoeuvre, lane_changes=False)  # brake first; the change goes on
    return _continued(facts, manoeuvre, reasoning == "cited") or first


def decide_frame(frame: Frame, cfg: RuleConfig | None = None, facts_cfg: FactsConfig | None = None,
                 manoeuvre: Manoeuvre | None = None) -> Decision:
    return decide(facts_from_frame(frame, facts_cfg), cfg, manoeuvre=manoeuvre)


__all__ = ["CONTINUE_IDS", "PREDICATE_FEATURES", "REASONING_STYLES", "RULE_IDS", "TABLE", "Decision", "Manoeuvre",
           "Rule", "RuleConfig", "decide", "decide_frame", "predicate_vector"]
