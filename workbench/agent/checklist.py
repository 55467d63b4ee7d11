"""The rule table's reasoning as a checklist: one short line per check, in the table's order, each opening with
its verdict, up to the check that decides.

``decide(facts, cfg, reasoning="checklist")`` (:mod:`workbench.agent.rules`) writes R this way instead of
citing the deciding rule's facts alone. Why: a cited R opens with the facts of the rule that fires, so its first
word already carries the whole first-match decision, and a small model trained from scratch has to take it
without a step in between. A checklist takes the same decision one local step at a time, like the table:

    Lanes: left free, right none. Lead: safe (a car 51 m ahead in the ego lane at 23.8 m/s, 0.7 m/s above the
    speed limit, time gap 2.0 s, time to collision 42.5 s). Speed: over the limit (I drive at 25.0 m/s, the limit
    is 23.1 m/s).
    Rule: Do not exceed the speed limit ... Therefore I should decelerate (DC).

Each verdict reads a fact D states (a lane's "free for a lane change", the ego line's "above it", a time gap)
and comes before the numbers it rests on, so a model that mis-copies a number does not decide from its copy; the
decision is the first check whose verdict acts. The numbers are D's, through the same formatters
(``builders.memory.quality`` checks that every number R cites is in D).

``reasoning="quoted"`` is the same checklist citing D's own phrases word for word (the ego line's for the speed
limit), after a colon because those phrases hold parentheses of their own:

    Lead: too close: a car 35 m ahead in the ego lane, at 12.0 m/s, 13.0 m/s below the speed limit, closing at
    10.0 m/s (time gap 1.6 s, time to collision 3.5 s). Speed: over the limit: the speed limit is 25.0 m/s (you
    are 3.0 m/s above it).

Why: the checklist's own wording (``I drive at 25.0 m/s``, ``a car 51 m ahead in the ego lane at 23.8 m/s``)
puts a number after words that precede several numbers in D (``at``), so copying it means knowing which one;
quoted, a number follows the words it follows in D, and a model copies it by finding those words. The
from-scratch CPU runs that failed copied a third of the checklist's numbers (``eval llm``'s diagnostics).

``reasoning="quoted_first"`` writes the same phrases before their verdict, a scratchpad:

    Lead: a car 45 m ahead in the ego lane, at 19.9 m/s, 5.6 m/s below the speed limit, closing at 2.8 m/s
    (time gap 2.0 s, time to collision 16.1 s), so safe.

Why: a verdict first is a comparison of a number of D taken in one step, at the token after ``Lead:``; the CPU
model guesses it and then writes numbers that fit its guess (11 % of them are D's). Copied first, the phrase is
a verbatim copy (what small transformers learn early), and the verdict compares a number a few tokens back.

``reasoning="stepwise"`` is ``quoted_first`` with the lead check taken apart: each number the lead verdict
weighs, copied, then compared with its one threshold; the free lanes judged for overtaking when the lead is slow:

    Lead: a car 39 m ahead in the ego lane; time gap 1.9 s, under 2 s; time to collision 32.5 s, 10 s or more;
    10.4 m/s below the speed limit, slower than my target; left lane: nothing ahead there, better, so slower than
    my target, I overtake on the left.

Why: with the numbers copied first, the lead verdict still weighs up to five numbers at one token. Here each
comparison is one number against one threshold, right after its copy, and the verdict reads the bands (the
table's order: a better free lane, then too close, then far enough), as a scratchpad takes an arithmetic problem
one digit at a time. docs/results.md has what the CPU model learns of each style.
"""

from __future__ import annotations

import re

from workbench.agent.facts import LaneFacts, SceneFacts, fmt_m, fmt_mps, fmt_mps2, fmt_s, time_gap_s
from workbench.agent.facts_text import (
    control_name,
    difference_text,
    lane_ahead_phrase,
    lead_braking_phrase,
    lead_sentence,
    lead_times,
    lead_vs_limit,
    light_phrase,
    obstacle_sentence,
    stop_time_phrase,
    stopping_phrase,
    traffic_item,
)
from workbench.agent.prompts import limit_margin_text

#: The checks in the table's order: (topic, the rule ids whose verdicts it states).
TOPICS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("light", ("red_light_stop", "red_light_approach", "stop_sign_stop", "stop_sign_approach")),
    ("obstacle", ("evade_left", "evade_right", "obstacle_stop", "obstacle_approach")),
    ("conflict", ("yield_stop", "yield")),
    ("route", ("route_left", "route_right")),
    ("lead", ("evade_braking_left", "evade_braking_right", "overtake_left", "overtake_right", "headway")),
    ("merge", ("merge_gap",)),
    ("speed", ("over_limit",)),
    ("keep_right", ("keep_right",)),
    ("route_wait", ("route_wait",)),
    ("below", ("below_limit",)),
)

LABELS = {"light": "Light", "obstacle": "Obstacle", "conflict": "Crossing", "route": "Navigation", "lead": "Lead",
          "merge": "Merging", "speed": "Speed", "keep_right": "Right lane", "route_wait": "Navigation", "below": "Road"}
VERDICTS = {
    "red_light_stop": "I stop", "red_light_approach": "I slow down", "stop_sign_stop": "I stop",
    "stop_sign_approach": "I slow down", "evade_left": "I pass it on the left", "evade_right": "I pass it on the right",
    "obstacle_stop": "I stop", "obstacle_approach": "I slow down before it", "yield_stop": "I stop and yield",
    "yield": "I slow down and yield", "route_left": "I change now", "route_right": "I change now",
    "overtake_left": "slower than my target, I overtake on the left",
    "overtake_right": "slower than my target, I overtake on the right", "headway": "too close",
    "evade_braking_left": "braking behind it is not enough, I pass it on the left",
    "evade_braking_right": "braking behind it is not enough, I pass it on the right",
    "merge_gap": "it merges in close ahead, I make room",
    "over_limit": "over the limit", "keep_right": "I keep right", "route_wait": "I wait for a gap",
    "below_limit": "the way is clear, I speed up",
}

#: overtake_right's verdict when the left lane is free but no better (the rule prefers the left)
OVERTAKE_RIGHT_PAST_LEFT = "slower than my target, the left lane is no better, I overtake on the right"
#: the styles that cite D's own phrases (checklist_text's ``style``)
QUOTED_STYLES = ("quoted", "quoted_first", "stepwise", "stepwise_quoted")
#: the styles whose lead check is taken apart into steps (``stepwise_quoted``: after D's whole lead phrase)
STEPWISE_STYLES = ("stepwise", "stepwise_quoted")
#: the stepwise lead check's threshold phrases (``under 2 s``, ``6 to 10 s``, ``1 m/s or more``): the rule table's
#: constants, not D's numbers (``builders.memory.quality`` strips them, as it strips the quoted rules)
THRESHOLD_PHRASE_RE = re.compile(
    r"\b(?:(?:under|over) \d+ (?:m/s²|m/s|s)|\d+ to \d+ s|\d+ (?:m/s²|m/s|s) or more)(?!\w)")
#: the check of a manoeuvre under way (a lane change or a stop carried through, a lane change not undone yet:
#: ``rules.decide(..., manoeuvre=...)``), right after the lanes
MANOEUVRE_LABEL = "Manoeuvre"
#: the labels a checklist R's checks open with
CHECK_LABELS = frozenset({"Lanes", MANOEUVRE_LABEL, *LABELS.values()})
#: added to a quiet lead verdict when the lead is slow enough to overtake but no free lane is better
NOT_OVERTAKEN = "slower than my target, but no free lane is better"
#: added to a quiet lead verdict when the lead is slower than the target but pulls away (it is not overtaken)
PULLS_AWAY = "slower than my target, but it pulls away"


def lane_word(lf: LaneFacts) -> str:
    if lf.exists is False:
        return "none"
    if lf.exists is None:
        return "unknown"
    return "free" if lf.free else "not free"


def _present(topic: str, f: SceneFacts) -> bool:
    if topic == "light":
        return f.light is not None
    if topic == "obstacle":
        return f.obstacle is not None
    if topic == "conflict":
        return f.nearest_conflict() is not None
    if topic in ("route", "route_wait"):
        return f.command in ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT")
    if topic == "keep_right":
        return f.right.free
    if topic == "merge":  # a vehicle ahead in an acceleration lane beside: it has to merge in
        return _merge_side(f) is not None
    return True  # lead, speed, below: always checked


def _merge_side(f: SceneFacts) -> str | None:
    """The side of the acceleration lane beside the ego with a vehicle ahead (the merge check's), else None."""
    return next((s for s in ("right", "left") if f.lane(s).kind == "acceleration" and f.lane(s).ahead is not None),
                None)


def _facts_text(topic: str, f: SceneFacts) -> str:
    """What the check reads, in D's numbers (no verdict; "" when there is nothing to cite)."""
    if topic == "light":
        lf = f.light
        return f"{control_name(lf)} {fmt_m(lf.distance_m)} ahead, stopping needs {fmt_mps2(lf.stop_need_mps2)}"
    if topic == "obstacle":
        o = f.obstacle
        tg = time_gap_s(o, f.ego_speed_mps)  # passing it needs >= 1.5 s of it: stated, as D does
        gap = "" if tg is None else f", time gap {fmt_s(tg)}"
        need = "" if f.stop_need_mps2 is None or f.ego_speed_mps <= 0.05 else f", stopping needs {fmt_mps2(f.stop_need_mps2)}"
        return f"{o.phrase()}{gap}{need}"
    if topic == "conflict":
        o = f.nearest_conflict()
        return f"{o.phrase()} passes close to me in {fmt_s(o.conflict_ttc_s)}; {stop_time_phrase(f)}"
    if topic == "route":
        side = "left" if f.command == "CHANGE_LANE_LEFT" else "right"
        return f"it asks for the {side} lane, which is {lane_word(f.lane(side))}"
    if topic == "lead":
        o = f.lead
        if o is None:
            return ""
        times = lead_times(o, f.ego_speed_mps)
        if o.ttc_s is None and o.closing_mps < -0.1:
            times.append(f"pulling away at {fmt_mps(-o.closing_mps)}")
        vs_limit = lead_vs_limit(f)  # what "slower than my target" rests on
        return ", ".join([f"{o.phrase()} at {fmt_mps(o.speed_mps)}", *([vs_limit] if vs_limit else []), *times])
    if topic == "merge":  # D's phrase of that vehicle: its time gap is what the check weighs
        return lane_ahead_phrase(f, _merge_side(f))
    if topic == "speed":
        lim = f"the limit is {fmt_mps(f.speed_limit_mps)}" if f.speed_limit_mps is not None else "no limit is known"
        return f"I drive at {fmt_mps(f.ego_speed_mps)}, {lim}"
    if topic == "keep_right":  # what keeping right weighs: the lane's vehicle ahead, the route, a standstill
        lf = f.right
        ahead = "nothing ahead there" if lf.ahead is None else lane_ahead_phrase(f, "right")
        why = ("; the navigation asks for a lane change" if f.command in ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT")
               else "; I am standing" if f.ego_standing else "")
        return f"it is free, {ahead}{why}"
    return ""  # route_wait, below: the verdict alone


def _quoted_text(topic: str, f: SceneFacts) -> str:
    """What the check reads, as D's own words around each number (the ``quoted`` style: a number is copied after
    the same words that precede it in D, so copying it is finding those words; "" when there is nothing to cite)."""
    if topic == "light":
        return light_phrase(f)
    if topic == "obstacle":
        return obstacle_sentence(f)
    if topic == "conflict":  # D's crossing / oncoming item, then its braking sentence
        o = f.nearest_conflict()
        return f"{traffic_item(o, f)}; {'I am standing' if f.ego_standing else stopping_phrase(f)}"
    if topic == "lead":
        return lead_sentence(f)
    if topic == "speed":  # the ego line's words: "The speed limit is 23.1 m/s (you are 1.9 m/s above it)."
        if f.speed_limit_mps is None:
            return ""
        return f"the speed limit is {fmt_mps(f.speed_limit_mps)} ({limit_margin_text(f.ego_speed_mps, f.speed_limit_mps)})"
    return _facts_text(topic, f)  # route, keep_right, route_wait, below: no numbers


def _band(value: float, cuts: tuple[float, float], last: float | None = None) -> str:
    """``under 2 s`` / ``2 to 3 s`` / ``3 to 4 s`` / ``over 4 s`` (``last`` None: the third is ``3 s or more``): the
    band of a time against the table's thresholds, as the table compares (``<`` the two cuts, ``<=`` ``last``)."""
    lo, mid = cuts
    if value < lo:
        return f"under {lo:g} s"
    if value < mid:
        return f"{lo:g} to {mid:g} s"
    if last is None:
        return f"{mid:g} s or more"
    return f"{mid:g} to {last:g} s" if value <= last else f"over {last:g} s"


def _lead_steps(f: SceneFacts, holds: dict, quote: bool = False) -> str:
    """The stepwise lead check: the lead, then each number its verdict weighs with that number's band, then (a
    slow lead) each free lane with whether it is better (module docstring). ``holds``: the table's predicates
    (``lead_slower``: the lead's speed alone against the target; ``pulls_away``: at 1 m/s or more) and ``cfg``,
    the rule table's :class:`~workbench.agent.rules.RuleConfig`, whose time thresholds the bands name."""
    o, c = f.lead, holds["cfg"]
    steps = [lead_sentence(f) if quote else o.phrase()]
    if f.ego_standing:  # no time gap: the table neither follows nor overtakes from a standstill
        return "; ".join([*steps, "I am standing"])
    gap_s = time_gap_s(o, f.ego_speed_mps)
    steps.append(f"time gap {fmt_s(gap_s)}, {_band(gap_s, (c.min_time_gap_s, c.clear_time_gap_s), c.overtake_time_gap_s)}")
    if o.ttc_s is not None:
        steps.append(f"time to collision {fmt_s(o.ttc_s)}, {_band(o.ttc_s, (c.ttc_dc_s, c.clear_ttc_s))}")
    elif o.closing_mps < -0.1:  # pulling away at 1 m/s or more lifts the headway rule's short gap
        steps.append(f"pulling away at {fmt_mps(-o.closing_mps)}, "
                     + ("1 m/s or more" if holds["pulls_away"] else "under 1 m/s"))
    braking, need = lead_braking_phrase(f), f.lead_stop_need_mps2
    if braking and need is not None:
        band = c.evade_brake_need_mps2
        steps.append(f"{braking}, " + (f"{band:g} m/s² or more" if need >= band else f"under {band:g} m/s²"))
    vs_limit = lead_vs_limit(f)
    if o.stopped:
        steps.append("it is stopped, not overtaken")
    elif vs_limit:
        steps.append(f"{vs_limit}, " + ("slower than my target" if holds["lead_slower"] else "not slower than my target"))
    if holds["slow_lead"]:
        for side in ("left", "right"):
            if f.lane(side).free:
                ahead = lane_ahead_phrase(f, side) if f.lane(side).ahead is not None else "nothing ahead there"
                steps.append(f"{side} lane: {ahead}, {'no better' if side in holds['no_better'] else 'better'}")
    return "; ".join(steps)


def _quiet_verdict(topic: str, f: SceneFacts, holds: dict) -> str:
    """The verdict of a check that does not decide."""
    if topic == "lead":
        return "none ahead in the ego lane" if f.lead is None else ("far enough" if holds["clear"] else "safe")
    if topic == "speed":
        if f.speed_limit_mps is None:
            return "no limit known"
        return "below the limit" if holds["below"] else "near the limit"
    return {"light": "it does not hold me", "obstacle": "it does not hold me", "conflict": "no conflict yet",
            "route": "not yet", "keep_right": "I stay", "merge": "it has room"}.get(topic, "")


def _passed_over(topic: str, f: SceneFacts, rule_id: str, deciding: bool, holds: dict) -> list[str]:
    """The free lanes a slow lead is not overtaken through because they are no better: on the lead check when
    it does not decide or when headway does (too close and not overtaken: the ego slows down instead), or the
    left lane when overtake_right decides."""
    if topic != "lead" or f.lead is None or not holds.get("slow_lead"):
        return []
    if rule_id == "overtake_right":
        return [side for side in holds["no_better"] if side == "left"]
    return list(holds["no_better"]) if not deciding or rule_id == "headway" else []


def _no_better_text(f: SceneFacts, sides: list[str], style: str) -> str:
    """The free lanes that are no better than the ego lane for overtaking, by their vehicle ahead against the
    lead: ``a car 27 m ahead in the left lane, 0.7 m/s slower than the lead`` (``quoted``: D's whole phrase)."""
    words = ("faster than", "slower than", "as fast as")
    return "; ".join(lane_ahead_phrase(f, side) if style in QUOTED_STYLES else
                     f"{a.phrase()}, {difference_text(a.speed_mps, f.lead.speed_mps, 'the lead', words)}"
                     for side in sides if (a := f.lane(side).ahead) is not None)


def checklist_text(f: SceneFacts, rule_id: str, holds: dict, style: str = "checklist") -> str:
    """R without the quoted rule and the decision: the checks up to (and with) the one of ``rule_id``.

    ``holds``: ``{"clear": the way ahead is clear for speeding up, "below": below the limit less the
    tolerance, "slow_lead": the lead is slow enough to overtake, "no_better": the free lanes that are no better
    for it, "lead_slower": the lead's speed at least the overtaking gain below the target, "pulls_away": the lead
    pulls away at 1 m/s or more, "away": the lead is slower than the target but pulls away, so it is not
    overtaken, "cfg": the table's config}`` (the table's predicates, passed in so the checklist never
    re-implements them). ``style``:
    ``checklist`` (each verdict with D's numbers), ``quoted`` (each check cites D's own phrases: ``Lead: safe: a
    car 51 m ahead in the ego lane, at 23.8 m/s, ...``), ``quoted_first`` (the same phrases, then the verdict:
    ``Lead: a car 51 m ahead ... (time gap 2.0 s), so safe.``), ``stepwise`` (quoted_first, the lead check's
    numbers each with its band: ``Lead: a car 51 m ahead in the ego lane; time gap 2.0 s, 2 to 3 s; ..., so safe.``;
    ``holds["cfg"]``, the rule table's config, gives the thresholds) or ``verdicts`` (the verdicts alone: ``Lead:
    safe. Speed: over the limit.``)."""
    lines = [f"Lanes: left {lane_word(f.left)}, right {lane_word(f.right)}."]
    for topic, rule_ids in TOPICS:
        if not _present(topic, f):
            continue
        deciding = rule_id in rule_ids
        verdict = VERDICTS[rule_id] if deciding else _quiet_verdict(topic, f, holds)
        if not verdict:
            continue  # a check with nothing to say (below the limit is stated by the speed check)
        passed_over = _passed_over(topic, f, rule_id, deciding, holds)
        if passed_over:  # say why a slow lead is not overtaken there (the rule's "better"), so that R explains S
            verdict = OVERTAKE_RIGHT_PAST_LEFT if rule_id == "overtake_right" else f"{verdict}, {NOT_OVERTAKEN}"
        elif topic == "lead" and holds.get("away") and (not deciding or rule_id == "headway"):
            verdict = f"{verdict}, {PULLS_AWAY}"  # slow but getting away: why it is not overtaken
        label = LABELS[topic]
        if style in STEPWISE_STYLES and topic == "lead" and f.lead is not None:
            cited = _lead_steps(f, holds, quote=style == "stepwise_quoted")  # its steps judge the free lanes
        else:
            cited = "" if style == "verdicts" else "; ".join(
                t for t in ((_facts_text if style == "checklist" else _quoted_text)(topic, f),
                            _no_better_text(f, passed_over, style)) if t)
        if not cited:
            lines.append(f"{label}: {verdict}.")
        elif style == "checklist":
            lines.append(f"{label}: {verdict} ({cited}).")
        elif style == "quoted":  # D's phrases hold parentheses of their own
            lines.append(f"{label}: {verdict}: {cited}.")
        else:  # quoted_first, stepwise: the copied phrases, then the verdict read off them
            lines.append(f"{label}: {cited}, so {verdict}.")
        if deciding:
            break
    return " ".join(lines)


def check_verdicts(answer: str) -> list[tuple[str, str]]:
    """The checks of a checklist R in any style, as ``(label, verdict)`` in order (``[]`` for a cited R): what
    ``eval llm`` compares with the teacher's to find the first check a model gets wrong. The verdict follows the
    last ``, so `` (``quoted_first``, ``stepwise``) or ends at the first `` (`` / ``: `` (``checklist``, ``quoted``)."""
    head = answer.split("## Decision")[0].removeprefix("## Reasoning").strip().split(" Rule: ")[0]
    if not head.startswith("Lanes: "):  # every checklist style opens with the lanes; a cited R does not
        return []
    checks = []
    for line in head.split(". "):
        label, sep, rest = line.partition(": ")
        if not sep or label not in CHECK_LABELS:
            continue
        rest = rest.rstrip(".")
        verdict = rest.rsplit(", so ", 1)[1] if ", so " in rest else re.split(r" \(|: ", rest, maxsplit=1)[0]
        checks.append((label, verdict))
    return checks
