"""Why a critical object matters to ego's next decision: the behavioural reasoning of the instruction data's
elaboration, as a rule table.

:func:`reasoning` computes the facts of one object once (:class:`Facts`: distance, lane, motion, own speed
against ego's, time to collision, light state, the command), then the first entry of ``REASONING_RULES``
whose predicate holds writes the text, with several phrasings chosen by the seeded ``random.Random``. For an
object without a 3-D position (DriveLM) it restates what the source's own QA says about it
(:func:`drivelm_facts`), never a distance or lane the data do not give.
"""

from __future__ import annotations

import random
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from workbench.agent.scene import ObjectContext
from workbench.agent.scene_text import (
    MOTION_TEXT,
    SPEEDLESS_MOTIONS,
    article,
    command_text,
    ego_speed,
    where_text,
)
from workbench.agent.vocabulary import OBSTACLES, VRUS
from workbench.logs.ctags import CTAG_RE, ctag_ids
from workbench.logs.schema import Frame


@dataclass
class Facts:
    """What the templates of one object may say (computed once, without the random generator)."""

    ctx: ObjectContext
    frame: Frame
    cmd: str  # the command as text ("following the lane")
    noun: str
    side: str
    where: str  # "12 m ahead on the left"
    cat: str
    reason: str  # the most important fired rule (scene.REASON_PRIORITY)
    motion: str
    lane: str
    ego_v: float | None  # ego speed, m/s (None: unknown)
    v: float  # the object's own speed, m/s
    ttc: float | None  # s
    state: str | None  # light state
    light_act: str  # what a red/yellow light asks of ego
    vru: bool
    collision_act: str
    yield_act: str
    gap: str  # ", 1.2 m to the left of ego's path" (VRUs), "" when unknown
    towards: bool  # a crossing VRU heads into ego's path
    lr: str  # the side of a neighbouring lane: "left" | "right"
    article: str  # of the noun

    @property
    def closing(self) -> float:
        return (self.ego_v or 0.0) - self.v


def facts_of(ctx: ObjectContext, frame: Frame) -> Facts:
    ego_v = ego_speed(frame)
    state = ctx.light_state
    act = "stop before the stop line" if state == "red" else "prepare to stop"
    if ctx.distance_m is not None and ego_v is not None and ego_v > 0.5:
        act += f" ({ctx.distance_m / ego_v:.1f} s away at the current {ego_v:.1f} m/s)"
    vru = ctx.obj.category in VRUS
    y = ctx.y_m or 0.0
    gap = f", {abs(ctx.y_m):.1f} m to the {'left' if y > 0 else 'right'} of ego's path" if ctx.y_m is not None else ""
    return Facts(
        ctx=ctx, frame=frame, cmd=command_text(frame.command), noun=ctx.noun, side=ctx.side, where=where_text(ctx),
        cat=ctx.obj.category, reason=ctx.reasons[0], motion=ctx.motion, lane=ctx.lane, ego_v=ego_v,
        v=ctx.speed_mps, ttc=ctx.ttc_s, state=state, light_act=act, vru=vru,
        collision_act="slow down and yield" if vru else "slow down or brake to avoid a collision",
        yield_act="yield and be ready to stop" if vru else "brake", gap=gap,
        towards=(y > 0) == (ctx.motion == "crossing_left_to_right") or abs(y) <= 0.5,
        lr="left" if ctx.lane == "left_lane" or y > 0 else "right", article=article(ctx.noun))


Template = Sequence[str] | Callable[[Facts, random.Random], str]


@dataclass(frozen=True)
class ReasoningRule:
    """``when`` the facts hold, ``text`` writes the reasoning: format strings over :class:`Facts` (one is
    picked by the generator; a single one consumes no randomness) or a function of (facts, rng)."""

    name: str
    when: Callable[[Facts], bool]
    text: Template


def _pick(rng: random.Random, options: Sequence[str]) -> str:
    return options[0] if len(options) == 1 else rng.choice(list(options))


def motion_phrase(ctx: ObjectContext, rng: random.Random) -> str:
    m = rng.choice(MOTION_TEXT[ctx.motion])
    if ctx.motion not in SPEEDLESS_MOTIONS:
        m += f" at {ctx.speed_mps:.1f} m/s"
    return m


def _annotated(f: Facts, rng: random.Random) -> str:
    src = drivelm_reasoning(f.ctx, f.frame, rng)
    if src is not None:
        return src
    what = "moving" if f.motion == "moving" else ("stationary" if f.motion == "stationary" else None)
    head = f"the source marks this {f.noun} {f.side}" + (f" ({what})" if what else "") + " as a key object"
    return head + rng.choice([f"; ego should keep it in view while {f.cmd}.",
                              f": ego's next move has to account for it while {f.cmd}."])


def _collision_moving(f: Facts, rng: random.Random) -> str:
    m = motion_phrase(f.ctx, rng)
    return rng.choice([f"the {f.noun} {f.where}, {m}, may reach ego's path in about {f.ttc:.1f} s: {f.collision_act}.",
                       f"on the current course the {f.noun} {f.where} comes close to ego within {f.ttc:.1f} s, "
                       f"so ego should {f.yield_act}."])


def _is(reason: str, extra: Callable[[Facts], bool] = lambda f: True) -> Callable[[Facts], bool]:
    return lambda f: f.reason == reason and extra(f)


#: First match wins. Traffic lights and stop signs are described by their category whatever rule fired.
REASONING_RULES: tuple[ReasoningRule, ...] = (
    # A wreck stays where it is and may shed debris or people: it is never "traffic" to follow.
    ReasoningRule("crashed_in_path", lambda f: f.ctx.status == "crashed" and f.lane in ("ego_lane", "crossing"), (
        "the crashed {noun} {where} blocks ego's lane: slow down, keep clear and change lanes or stop before it.",
        "a wrecked {noun} lies in ego's path {where}; ego must brake and steer around it only with a free "
        "neighbouring lane.")),
    ReasoningRule("crashed", lambda f: f.ctx.status == "crashed", (
        "the crashed {noun} {where} will not move: pass it slowly with a wide gap, watching for people or debris.",
        "a wrecked {noun} {where}: ego should slow down while passing it and not count on it moving.")),
    ReasoningRule("light_stop", lambda f: f.cat == "traffic_light" and f.state in ("red", "yellow"), (
        "a {state} traffic light {where} matters while {cmd}: {light_act}.",
        "the light {where} is {state} and ego is {cmd}, so ego must {light_act}.")),
    ReasoningRule("light_green", lambda f: f.cat == "traffic_light" and f.state == "green", (
        "a green traffic light {where}: ego may proceed while {cmd}, watching for crossing traffic.",
        "the light {where} is green, so ego can keep {cmd} but should stay alert.")),
    ReasoningRule("light_unknown", lambda f: f.cat == "traffic_light", (
        "a traffic light {where} matters while {cmd}: slow down and check its state.",
        "ego is approaching a traffic light {where} while {cmd}; its state decides whether to stop, so slow down "
        "until it is clear.")),
    ReasoningRule("stop_sign", lambda f: f.cat == "stop_sign", (
        "a stop sign {where} matters while {cmd}: stop at the intersection.",
        "because of the stop sign {where}, ego must come to a full stop at the intersection before {cmd}.")),
    ReasoningRule("annotated", _is("annotated"), _annotated),
    # A standing object does not "reach" anything: ego closes on it.
    ReasoningRule("collision_stationary", _is("collision_risk", lambda f: f.motion == "stationary"), (
        "ego would reach the stationary {noun} {where} in about {ttc:.1f} s on its current course: {collision_act}.",
        "the {noun} {where} is not moving and lies on ego's course, about {ttc:.1f} s away, so ego should "
        "{yield_act}.")),
    ReasoningRule("collision_moving", _is("collision_risk"), _collision_moving),
    ReasoningRule("vru_crossing_away", _is("vru_near_path", lambda f: f.motion.startswith("crossing") and not f.towards), (
        "the {noun} {where}{gap}, is crossing away from ego's path: keep watching it and pass slowly.",
        "a {noun} {where}{gap}, has crossed ego's path and is moving away; ego may go on slowly but stay ready to "
        "stop.")),
    ReasoningRule("vru_crossing_towards", _is("vru_near_path", lambda f: f.motion.startswith("crossing")), (
        "the {noun} {where}{gap}, is crossing towards ego's path: slow down and yield.",
        "a {noun} crossing {where}{gap}, is heading into ego's path: ego must give way and be ready to stop.")),
    ReasoningRule("vru_standing", _is("vru_near_path", lambda f: f.motion == "stationary"), (
        "a {noun} stands {where}{gap}: pass slowly and be ready to stop if it steps in.",
        "the {noun} {where}{gap} is not moving but could step into ego's path, so ego should slow down.")),
    ReasoningRule("vru_near", _is("vru_near_path"), (
        "a vulnerable {noun} {where}{gap} is near ego's path: slow down and yield if it moves in.",
        "the {noun} {where}{gap} could enter ego's path, so ego should be ready to stop.")),
    ReasoningRule("path_crossing", _is("in_path", lambda f: f.lane == "crossing" or f.motion.startswith("crossing")), (
        "the {noun} {where} is crossing ego's path: yield before proceeding.",
        "the {noun} crosses ego's path {where}, so ego must give way.")),
    ReasoningRule("path_obstacle", _is("in_path", lambda f: f.cat in OBSTACLES), (
        "{article} {noun} lies in ego's lane {where}: slow down and steer around it or stop while {cmd}.",)),
    ReasoningRule("path_stopped", _is("in_path", lambda f: f.motion == "stationary"), (
        "it is stopped in ego's lane {where}: slow down and stop behind it or change lanes.",
        "a stationary {noun} blocks ego's lane {where}, so ego has to slow down.")),
    ReasoningRule("path_oncoming", _is("in_path", lambda f: f.motion == "oncoming"), (
        "the {noun} {where} is oncoming in ego's lane: slow down and keep to the side.",)),
    ReasoningRule("path_slower_lead", _is("in_path", lambda f: f.ego_v is not None and f.v < f.ego_v - 1.0), (
        "the leading {noun} {where} is slower than ego ({v:.1f} vs {ego_v:.1f} m/s): slow down to keep a safe gap "
        "while {cmd}.",
        "ego closes on the {noun} {where} at {closing:.1f} m/s, so it should ease off and keep the gap.")),
    ReasoningRule("path_lead", _is("in_path"), (
        "the {noun} {where} in ego's lane sets ego's safe speed: keep the gap and slow down if it brakes while "
        "{cmd}.",
        "as the leading {noun} ({where}, {v:.1f} m/s), it sets ego's safe speed: keep the gap.")),
    ReasoningRule("adjacent_target_lane", _is("adjacent_lane", lambda f: f.frame.command == f"CHANGE_LANE_{f.lr.upper()}"), (
        "the {noun} {where} occupies the {lr} lane, so ego must wait for a gap before changing lanes to the {lr}.",)),
    ReasoningRule("oncoming_passed", _is("adjacent_lane", lambda f: f.lane == "oncoming" and f.ctx.x_m is not None
                                         and f.ctx.x_m < -1.0), (
        "the oncoming {noun} {where} has already passed ego: keep to ego's lane.",
        "the oncoming {noun} is past ego ({where}); it no longer limits ego's plan.")),
    ReasoningRule("oncoming_left_turn", _is("adjacent_lane", lambda f: f.lane == "oncoming"
                                            and f.frame.command == "LEFT"), (
        "ego is turning left across the oncoming {noun} {where}: wait until it has passed.",)),
    ReasoningRule("oncoming", _is("adjacent_lane", lambda f: f.lane == "oncoming"), (
        "oncoming {noun} {where}: ego should stay in its lane and not turn across it.",
        "the oncoming {noun} {where} approaches at {v:.1f} m/s: stay in ego's lane and do not cut across it.")),
    ReasoningRule("adjacent_stopped", _is("adjacent_lane", lambda f: f.motion == "stationary"), (
        "a stopped {noun} in the {lr} lane {where}: it narrows the road on the {lr}, so pass it with care.",
        "the {noun} {where} stands in the {lr} lane; ego can pass while {cmd} but should watch for a door or a "
        "sudden pull-out.")),
    ReasoningRule("adjacent", _is("adjacent_lane"), (
        "the {noun} {where} in the {lr} lane ({v:.1f} m/s) could cut in while ego is {cmd}.",
        "it drives beside ego in the {lr} lane {where} and could cut in, so keep the lateral gap.")),
    ReasoningRule("traffic_control", _is("traffic_control"), ("{article} {noun} {where}: follow its rule while {cmd}.",)),
    ReasoningRule("near", lambda f: True, (
        "the {noun} {where} is close to ego's way while {cmd}.",
        "ego's next move while {cmd} has to account for the {noun} {where}.")),
)


def _fields(f: Facts) -> dict:
    return {**vars(f), "closing": f.closing}


def reasoning(ctx: ObjectContext, frame: Frame, rng: random.Random) -> str:
    """Why the object matters to ego's next decision (module docstring): the first matching rule's text."""
    f = facts_of(ctx, frame)
    rule = next(r for r in REASONING_RULES if r.when(f))
    if callable(rule.text):
        return rule.text(f, rng)
    fields = _fields(f)
    return _pick(rng, [t.format(**fields) for t in rule.text])


# ----------------------------------------------------------------------------------------------- DriveLM QA

def _clean(s: str) -> str:
    s = CTAG_RE.sub("it", s.strip()).strip().rstrip(".").strip()
    return s[:1].lower() + s[1:]


def _has(phrase: str) -> Callable[[str], bool]:
    return lambda q: phrase in q


#: (question test, fact key, how the answer becomes the fact), in order: the first match per question wins.
_QA_FACTS: tuple[tuple[Callable[[str], bool], str, Callable[[str], str]], ...] = (
    (_has("most possible action of the ego vehicle"), "ego_action", _clean),
    # "Keep going straight." or "The future state of <c3,...> is to decelerate ..."
    (_has("future state of"), "future", lambda a: re.sub(r"^the future state of it is (?:to )?", "", _clean(a))),
    (_has("in the moving direction of the ego vehicle"), "in_ego_direction",
     lambda a: "yes" if a.lower().startswith("yes") else "no"),
    (_has("probability of colliding with"), "collision", _clean),
    (lambda q: re.search(r"what does .* mean", q) is not None, "meaning", _clean),
    (_has("moving status of"), "status", _clean),
)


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
    for q in frame.qa:
        if ctag_ids(q.question) != [track_id]:  # only questions about this object alone
            continue
        ql, a = q.question.lower(), q.answer.strip()
        if "what actions could the ego vehicle take based on" in ql:
            m = re.search(r"action is to ([^,.;]+)", a, re.I)
            r = re.search(r"reason(?: being| is)? that ([^,.;]+)", a, re.I)
            if m:
                out.setdefault("ego_action", _clean(m.group(1)))
            if r:
                out.setdefault("because", _clean(r.group(1)))
            continue
        if not a:
            continue
        hit = next(((k, conv) for test, k, conv in _QA_FACTS if test(ql)), None)
        if hit is not None:
            out.setdefault(hit[0], hit[1](a))
    return out


def drivelm_reasoning(ctx: ObjectContext, frame: Frame, rng: random.Random) -> str | None:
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
