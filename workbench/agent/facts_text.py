"""The scene description D and the phrases R quotes from it, rendered from :class:`SceneFacts` with the formatters
of :mod:`workbench.agent.facts` (one phrase function per fact, so D, the rule table's cited reasoning and the
checklist say a fact in the same words and rounding).
"""

from __future__ import annotations

import random
from collections.abc import Callable

from workbench.agent.facts import (
    NAV_TEXT,
    LightFact,
    ObjectFact,
    SceneFacts,
    fmt_m,
    fmt_mps,
    fmt_mps2,
    fmt_s,
    time_gap_s,
)


def control_name(lf: LightFact) -> str:
    """``a red traffic light`` / ``a stop sign``."""
    return "a stop sign" if lf.state == "stop" else f"a {lf.state} traffic light"


def closing_text(o: ObjectFact) -> str:
    """``closing at 3.6 m/s`` / ``pulling away at 1.2 m/s`` / ``at a steady gap``."""
    if o.closing_mps > 0.1:
        return f"closing at {fmt_mps(o.closing_mps)}"
    if o.closing_mps < -0.1:
        return f"pulling away at {fmt_mps(-o.closing_mps)}"
    return "at a steady gap"


#: ``difference_text`` words (more, less, equal) of a speed against the speed limit.
LIMIT_WORDS = ("above", "below", "at")


def difference_text(value: float, ref_value: float, ref: str, words: tuple[str, str, str],
                    fmt: Callable[[float], str] = fmt_mps) -> str:
    """``2.3 m/s below the speed limit`` / ``1.0 m/s faster than the lead`` / ``0.4 s after ego could stop``: a value
    against a reference as one number, the difference of the two rounded to 0.1 as D prints them (so it agrees with
    both). ``words``: (more, less, equal), e.g. ``LIMIT_WORDS`` or ``("faster than", "slower than", "as fast as")``;
    ``fmt``: the unit's formatter."""
    diff = round(value, 1) - round(ref_value, 1)
    if abs(diff) < 0.05:
        return f"{words[2]} {ref}"
    return f"{fmt(abs(diff))} {words[0] if diff > 0 else words[1]} {ref}"


def lead_vs_limit(f: SceneFacts) -> str:
    """``2.3 m/s below the speed limit`` for the lead ("" without a lead or a known limit): overtaking weighs it
    (rules: ``overtake_left``), and a model trained from scratch reads one number far more easily than it subtracts
    two written in different sentences (the same reason as the ego line's ``you are 1.9 m/s above it``)."""
    if f.lead is None or f.speed_limit_mps is None:
        return ""
    return difference_text(f.lead.speed_mps, f.speed_limit_mps, "the speed limit", LIMIT_WORDS)


def lead_sentence(f: SceneFacts) -> str:
    o = f.lead
    if o is None:
        return ""
    times = lead_times(o, f.ego_speed_mps)
    vs_limit = lead_vs_limit(f)
    braking = lead_braking_phrase(f)
    return (f"{o.phrase()}, at {fmt_mps(o.speed_mps)}" + (f", {vs_limit}" if vs_limit else "")
            + f", {closing_text(o)}" + (f" ({', '.join(times)})" if times else "") + (f"; {braking}" if braking else ""))


def lead_braking_phrase(f: SceneFacts) -> str:
    """``braking at 4.7 m/s², stopping 2 m behind where it stops needs 5.7 m/s²`` (a lead braking at least
    ``LEAD_BRAKING_STATED_MPS2``; "" otherwise): whether braking behind it is enough."""
    b, need = f.lead_braking_mps2, f.lead_stop_need_mps2
    if b is None:
        return ""
    text = f"braking at {fmt_mps2(b)}"
    if need is None:
        return text
    return f"{text}, stopping {fmt_m(f.stop_margin_m)} behind where it stops needs {fmt_mps2(need)}"


def lead_times(o: ObjectFact, ego_speed_mps: float) -> list[str]:
    """``["time gap 2.0 s", "time to collision 42.5 s"]``: those of the two that are defined, as D states them."""
    tg = time_gap_s(o, ego_speed_mps)
    times = [f"time gap {fmt_s(tg)}"] if tg is not None else []
    if o.ttc_s is not None:
        times.append(f"time to collision {fmt_s(o.ttc_s)}")
    return times


def stopping_phrase(f: SceneFacts) -> str:
    """``ego stops within 8 m in 1.6 s`` (at the ``max_brake_mps2`` bound)."""
    return f"ego stops within {fmt_m(f.stopping_distance_m)} in {fmt_s(f.stop_time_s)}"


def stop_before_text(o: ObjectFact, f: SceneFacts) -> str:
    """``0.9 s before ego could stop`` / ``0.4 s after ego could stop``: when a conflicting vehicle passes against
    ego's stopping time, as one number (yielding stops only when ego can stop first: rules ``yield_stop``); "" when
    ego stands."""
    if f.ego_standing or o.conflict_ttc_s is None:
        return ""
    return difference_text(o.conflict_ttc_s, f.stop_time_s, "ego could stop", ("after", "before", "as"), fmt_s)


def traffic_item(o: ObjectFact, f: SceneFacts, crossing: bool = False) -> str:
    """One crossing / oncoming vehicle as D lists it (``..., passing close to ego in 4.3 s, 1.2 s after ego could
    stop`` when it does)."""
    head = f"{o.phrase()} at {fmt_mps(o.speed_mps)}"
    if o.position == "beside" and o.lane in ("crossing", "oncoming"):  # level with the ego: how far to the side
        head += f", {fmt_m(abs(o.y_m))} to the {'left' if o.y_m > 0 else 'right'}"
    if o.conflict_ttc_s is not None:
        return head + conflict_text(o, f)
    return f"{head}, not on a collision course" if crossing else head


def light_phrase(f: SceneFacts) -> str:
    """``a red traffic light, 18 m ahead, stopping 2 m short of it needs 3.1 m/s²`` (``f.light`` set)."""
    lf = f.light
    need = (f", stopping {fmt_m(f.stop_margin_m)} short of it needs {fmt_mps2(lf.stop_need_mps2)}"
            if lf.state != "green" and f.ego_speed_mps > 0.05 else "")
    return f"{control_name(lf)}, {fmt_m(lf.distance_m)} ahead{need}"


def stop_time_phrase(f: SceneFacts) -> str:
    """What decides between stopping and slowing for crossing traffic: ``I am standing`` (at most 0.5 m/s, the
    rule table's standstill) or ``stopping takes me 1.6 s`` (D's stopping time)."""
    return "I am standing" if f.ego_standing else f"stopping takes me {fmt_s(f.stop_time_s)}"


def obstacle_sentence(f: SceneFacts) -> str:
    o = f.obstacle
    if o is None or f.stop_need_mps2 is None:
        return ""
    if f.ego_speed_mps <= 0.05:
        return f"{o.phrase()}; ego is standing still"
    tg = time_gap_s(o, f.ego_speed_mps)
    gap_t = f" (time gap {fmt_s(tg)})" if tg is not None else ""
    return (f"{o.phrase()}{gap_t}; stopping {fmt_m(f.stop_margin_m)} short of it needs {fmt_mps2(f.stop_need_mps2)} "
            f"(braking limit {fmt_mps2(f.max_brake_mps2)})")


def lane_ahead_phrase(f: SceneFacts, side: str) -> str:
    """``a car 16 m ahead in the right lane at 23.3 m/s, 1.2 m/s faster than the lead (0.7 s away), closing at 1.7
    m/s`` (``lf.ahead`` set): the speed against the lead (without one: against the speed limit) and the time gap
    that overtaking and keeping right weigh (rules: ``overtake_left``, ``keep_right``), the gap in the rule's
    words so that "time gap" in D stays the lead's."""
    lf = f.lane(side)
    a = lf.ahead
    if f.lead is not None:
        vs = ", " + difference_text(a.speed_mps, f.lead.speed_mps, "the lead", ("faster than", "slower than", "as fast as"))
    elif f.speed_limit_mps is not None:
        vs = ", " + difference_text(a.speed_mps, f.speed_limit_mps, "the speed limit", LIMIT_WORDS)
    else:
        vs = ""
    tg = f" ({fmt_s(lf.ahead_time_gap_s)} away)" if lf.ahead_time_gap_s is not None else ""
    return f"{a.phrase()} at {fmt_mps(a.speed_mps)}{vs}{tg}, {closing_text(a)}"


def conflict_text(o: ObjectFact, f: SceneFacts) -> str:
    """``, passing close to ego in 1.4 s, 0.4 s before ego could stop`` for a vehicle that comes close ("" else)."""
    if o.conflict_ttc_s is None:
        return ""
    before = stop_before_text(o, f)
    return f", passing close to ego in {fmt_s(o.conflict_ttc_s)}" + (f", {before}" if before else "")


def lane_sentence(f: SceneFacts, side: str) -> str:
    lf = f.lane(side)
    head = f"{lf.side.capitalize()} lane: "
    if lf.exists is False:
        return head + f"none (ego is in the {lf.side}most lane)."
    if lf.exists is None:
        return head + "not known to exist."
    parts = []
    # A vehicle there whose path leaves its lane across the ego's says when it comes close (the yield rules').
    if lf.beside is not None:
        parts.append(f"{lf.beside.phrase()} at {fmt_mps(lf.beside.speed_mps)}{conflict_text(lf.beside, f)}")
    if lf.ahead is not None and lf.kind == "oncoming":  # its traffic comes towards the ego: nothing to compare
        parts.append(f"{lf.ahead.phrase()} at {fmt_mps(lf.ahead.speed_mps)}, {closing_text(lf.ahead)}"
                     f"{conflict_text(lf.ahead, f)}")
    elif lf.ahead is not None:
        parts.append(lane_ahead_phrase(f, side) + conflict_text(lf.ahead, f))
    if lf.behind is not None:
        parts.append(f"{lf.behind.phrase()} at {fmt_mps(lf.behind.speed_mps)}, {closing_text(lf.behind)}"
                     f"{conflict_text(lf.behind, f)}")
    if lf.beyond is not None:  # two lanes over, level with the ego: it may move into this lane at the same moment
        parts.append(f"{lf.beyond.phrase()} at {fmt_mps(lf.beyond.speed_mps)}")
    body = "; ".join(parts) if parts else "no vehicle within range"
    free = "free for a lane change" if lf.free else f"not free for a lane change ({lf.blocked_by})"
    return head + f"{body}; {free}."


def lane_change_sentence(side: int) -> str:
    """``Ego is changing lanes to the left (under way).``: a lane change the ego has begun (-1 left, +1 right),
    which the rule table carries through (``rules``: continue_left / continue_right)."""
    return f"Ego is changing lanes to the {'left' if side < 0 else 'right'} (under way)."


def follower_sentence(o: ObjectFact) -> str:
    """``Behind: a car 10 m behind in the ego lane at 6.0 m/s, closing at 3.5 m/s (time to collision 2.9 s).``"""
    ttc = f" (time to collision {fmt_s(o.ttc_s)})" if o.ttc_s is not None else ""
    return f"Behind: {o.phrase()} at {fmt_mps(o.speed_mps)}, {closing_text(o)}{ttc}."


def merging_sentence(f: SceneFacts) -> str:
    """``Merging traffic (ego's lane joins the main road on the left): a car 10 m ahead on the main road at 17.6
    m/s, 15 m to the left, pulling away at 0.3 m/s; ...``: the road the ego merges into, each vehicle with how far
    to the side it is (which of its lanes) and, unless level with the ego, whether the gap to it shrinks."""
    items = []
    for o in f.merging:
        item = f"{o.phrase()} at {fmt_mps(o.speed_mps)}, {fmt_m(abs(o.y_m))} to the {'left' if o.y_m > 0 else 'right'}"
        items.append(item if o.position == "beside" else f"{item}, {closing_text(o)}")
    body = "; ".join(items) if items else "no vehicle within range"
    return f"Merging traffic (ego's lane joins the main road on the {f.merge_side}): {body}."


def describe_facts(f: SceneFacts, rng: random.Random) -> str:
    """The scene description D: every fact the rules cite, in the formatters' rounding (module docstring).

    The ego lane ahead (lead vehicle, then an obstacle beyond it) comes last, next to the prompt's short ego line:
    a small model trained from scratch reads the numbers closest to its answer most reliably, and the lead's time
    gap decides more rules than any other number. The differences the rules compare across sentences (the lead
    against the limit, a lane's vehicle ahead against the lead, crossing traffic against the stopping time) are
    stated as one number each, so no rule needs arithmetic across sentences (docs/results.md has the measured
    effect of both choices). ``rng`` varies the framing words only (seed it per frame for deterministic text)."""
    out = [f"Navigation: {NAV_TEXT.get(f.command or '', 'none given')}."]
    limit = (f"the speed limit is {fmt_mps(f.speed_limit_mps)}" if f.speed_limit_mps is not None
             else "no speed limit is known")
    out.append(rng.choice([f"Ego drives at {fmt_mps(f.ego_speed_mps)}; {limit}.",
                           f"The ego vehicle's speed is {fmt_mps(f.ego_speed_mps)} and {limit}."]))
    if f.ego_speed_mps > 0.05:
        out.append(f"Braking at the {fmt_mps2(f.max_brake_mps2)} limit, {stopping_phrase(f)}.")
    if f.lane_change_under_way:
        out.append(lane_change_sentence(f.lane_change_under_way))
    out.append(lane_sentence(f, "left"))
    out.append(lane_sentence(f, "right"))
    if f.merge_side is not None:
        out.append(merging_sentence(f))
    if f.crossing:
        out.append("Crossing traffic: " + "; ".join(traffic_item(o, f, crossing=True) for o in f.crossing) + ".")
    if f.oncoming:
        out.append("Oncoming traffic: " + "; ".join(traffic_item(o, f) for o in f.oncoming) + ".")
    if not f.crossing and not f.oncoming:
        out.append(rng.choice(["No crossing or oncoming traffic.", "There is no crossing or oncoming traffic."]))
    if f.follower is not None:
        out.append(follower_sentence(f.follower))
    others = [o for role, o in f.named() if role == "stationary"]  # those no other sentence names
    if others:
        out.append("Also stationary: " + "; ".join(o.phrase() + conflict_text(o, f) for o in others) + ".")
    if f.light is not None:
        out.append(f"Traffic control: {light_phrase(f)}.")
    if f.lead is None:
        out.append(rng.choice(["The ego lane is clear ahead within range.", "Nothing is ahead in the ego lane within range."]))
    else:
        out.append(rng.choice(["Lead vehicle: ", "The lead vehicle is "]) + lead_sentence(f) + ".")
    if f.obstacle is not None and f.obstacle is not f.lead:
        out.append(f"Farther ahead, {obstacle_sentence(f)}.")
    elif f.obstacle is not None:
        out.append(f"The lead is an obstacle: {obstacle_sentence(f)}.")
    return " ".join(out)


