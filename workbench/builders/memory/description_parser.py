"""Read the template scene description D back into the facts the rule table decides on.

The memory build's check ``decisions_follow_d`` (:mod:`workbench.builders.memory.quality`) recomputes every
decision from D's own text, not from the facts object D was rendered from: :func:`parse_description` parses the
sentences of :func:`workbench.agent.facts_text.describe_facts` into a :class:`~workbench.agent.facts.SceneFacts`
and :func:`workbench.agent.rules.decide` takes it from there. A D that does not state what the decision turned
on (a dropped sentence, a number rounded differently, a record whose S was written for another scene) then
decides otherwise.

What is read: the navigation command, ego speed and speed limit, the braking bound and the stopping margin; each
neighbour lane (exists / unknown / none; its vehicles beside, ahead (with ``(X s away)``) and behind; free or
not; a vehicle two lanes over level with the ego); crossing and oncoming vehicles with their ``passing close to ego in X s``; the traffic control and what
halting short of it needs; the lead (speed, closing, stopped / crashed) and the obstacle in the ego lane with its
``needs X m/s²``; the other stationary vehicles; a lane change under way (``Ego is changing lanes to the left
(under way).``); when a neighbour lane's vehicle is ``passing close to ego in X s``; the follower closing in
(``Behind: ...``) and the merging traffic with the side the ego's lane joins the main road on. Not read: the stated
differences (``1.2 m/s faster than the lead``), which the rules recompute from the two values; why a lane is not
free is kept as text (and names the lane's kind: an acceleration, oncoming or another road's lane). A VLM's free text is not parsed
(:class:`DescriptionParseError`).
"""

from __future__ import annotations

import math
import re

from workbench.agent.facts import MAX_BRAKE_MPS2, NAV_TEXT, LaneFacts, LightFact, ObjectFact, SceneFacts
from workbench.agent.vocabulary import OBSTACLES, category_noun
from workbench.logs.schema import CATEGORIES


class DescriptionParseError(ValueError):
    """D is not in the template's phrasing (e.g. a VLM's summary)."""


_CATEGORY_OF_NOUN = {category_noun(c): c for c in CATEGORIES}
_NOUNS = "|".join(sorted(map(re.escape, _CATEGORY_OF_NOUN), key=len, reverse=True))
_OBJECT = re.compile(
    rf"\ban? (?P<qual>crashed |stopped )?(?P<noun>{_NOUNS}) (?:(?P<beside>beside ego)|(?P<gap>\d+) m "
    r"(?P<pos>ahead|behind))(?P<lane> in the (?:ego|left|right) lane| crossing ego's path| oncoming| on the main road"
    r"| two lanes to the (?:left|right))?"
    r"(?P<side> from the (?:left|right))?")
_SPEED = re.compile(r"^,? at (\d+(?:\.\d+)?) m/s")
_CLOSING = re.compile(r"\b(closing at|pulling away at) (\d+(?:\.\d+)?) m/s|\bat a steady gap")
_SENTENCE = re.compile(r"(?<=\.) (?=[A-Z])")
_NAV_OF_TEXT = {v: k for k, v in NAV_TEXT.items()}
#: why a lane is never free (``agent.facts`` lane kinds), as D opens its reason
_KIND_WORDS = {"acceleration": "it is the acceleration lane", "oncoming": "it is the oncoming lane",
               "closed": "it is another road's lane"}
_LANES = {" in the ego lane": "ego_lane", " in the left lane": "left_lane", " in the right lane": "right_lane",
          " crossing ego's path": "crossing", " oncoming": "oncoming", " on the main road": "main_road",
          " two lanes to the left": "left_beyond", " two lanes to the right": "right_beyond"}


def _num(pattern: str, text: str, default: float | None = None) -> float | None:
    m = re.search(pattern, text)
    return float(m.group(1)) if m else default


def _object(text: str, index: int) -> ObjectFact:
    """The first object phrase of ``text`` and what follows it up to the end of ``text`` (speed, closing, the
    time of a close approach)."""
    m = _OBJECT.search(text)
    if m is None:
        raise DescriptionParseError(f"no object phrase in {text!r}")
    noun, qual = m.group("noun"), (m.group("qual") or "").strip()
    category = _CATEGORY_OF_NOUN[noun]
    lane = _LANES.get(m.group("lane") or "", "other")
    position = "beside" if m.group("beside") else m.group("pos")
    gap = 0.0 if position == "beside" else float(m.group("gap"))
    rest = text[m.end():]
    speed = _SPEED.match(rest)
    closing = _CLOSING.search(rest)
    closing_mps = 0.0
    if closing is not None and closing.group(1):
        closing_mps = float(closing.group(2)) * (1 if closing.group(1) == "closing at" else -1)
    side = m.group("side") or ""
    y = (1.0 if side.endswith("left") or lane in ("left_lane", "left_beyond") else
         -1.0 if side or lane in ("right_lane", "right_beyond") else 0.0)
    lateral = re.match(r"^,? at [\d.]+ m/s, (\d+) m to the (left|right)", rest)  # crossing beside; main road
    if lateral:
        y = float(lateral.group(1)) * (1 if lateral.group(2) == "left" else -1)
    return ObjectFact(
        track_id=f"d{index}", category=category, noun=noun, lane=lane, x_m=gap if position != "behind" else -gap,
        y_m=y, distance_m=gap, gap_m=gap, position=position, speed_mps=float(speed.group(1)) if speed else 0.0,
        closing_mps=closing_mps, stopped=bool(qual) or category in OBSTACLES, crashed=qual == "crashed",
        conflict_ttc_s=_num(r"passing close to ego in (\d+(?:\.\d+)?) s", rest),
        accel_mps2=None if (b := _num(r"braking at (\d+(?:\.\d+)?) m/s²", rest)) is None else -b)


def _lane(side: str, sentence: str | None, index: list[int]) -> LaneFacts:
    if sentence is None:
        raise DescriptionParseError(f"D has no {side} lane sentence")
    body = sentence.split(": ", 1)[1]
    if body.startswith("none"):
        return LaneFacts(side, False, blocked_by="there is no such lane")
    if body.startswith("not known to exist"):
        return LaneFacts(side, None, blocked_by="it is not known to exist")
    free = re.search(r"; (not )?free for a lane change", body)
    if free is None:
        raise DescriptionParseError(f"{side} lane: no 'free for a lane change' in {sentence!r}")
    lf = LaneFacts(side, True, free=free.group(1) is None,
                   blocked_by=body[free.end():].strip(" ().") if free.group(1) else "")
    kind = next((k for k, words in _KIND_WORDS.items() if lf.blocked_by.startswith(words)), None)
    if kind is not None and hasattr(lf, "kind"):  # a lane the ego may not enter: how D words its vehicles
        lf.kind, lf.ends_m = kind, _num(r"ends in (\d+) m", lf.blocked_by)
    for part in body[:free.start()].split("; "):
        if part == "no vehicle within range":
            continue
        index[0] += 1
        o = _object(part, index[0])
        setattr(lf, "beyond" if o.lane.endswith("_beyond") else o.position, o)
        if o.position == "ahead":
            lf.ahead_time_gap_s = _num(r"\((\d+(?:\.\d+)?) s away\)", part)
    return lf


def parse_description(text: str) -> SceneFacts:
    """The :class:`SceneFacts` the rule table needs, read from a template D (module docstring)."""
    sentences = _SENTENCE.split(text.strip())
    starts = {s.split(":", 1)[0] if ":" in s[:20] else s[:20]: s for s in sentences}
    nav = next((s for s in sentences if s.startswith("Navigation: ")), None)
    speed = _num(r"(?:Ego drives at|The ego vehicle's speed is) (\d+(?:\.\d+)?) m/s", text)
    if nav is None or speed is None:
        raise DescriptionParseError("no 'Navigation:' sentence or no ego speed: not a template D")
    command = _NAV_OF_TEXT.get(nav[len("Navigation: "):].rstrip("."))
    max_brake = _num(r"Braking at the (\d+(?:\.\d+)?) m/s² limit", text, MAX_BRAKE_MPS2)
    margin = _num(r"stopping (\d+) m short", text, 2.0)
    index = [0]
    left, right = (_lane(side, starts.get(f"{side.capitalize()} lane"), index) for side in ("left", "right"))

    def items(key: str) -> list[ObjectFact]:
        s = starts.get(key)
        if s is None:
            return []
        index[0] += 10
        return [_object(part, index[0] + k) for k, part in enumerate(s.split(": ", 1)[1].rstrip(".").split("; "))]

    follower_s = starts.get("Behind")
    follower = _object(follower_s, 200) if follower_s is not None else None
    merge = next((s for s in sentences if s.startswith("Merging traffic (")), None)
    merge_side, merging = None, []
    if merge is not None:
        m = re.match(r"Merging traffic \(ego's lane joins the main road on the (left|right)\): (.*)\.$", merge)
        if m is None:
            raise DescriptionParseError(f"unreadable merging traffic {merge!r}")
        merge_side = m.group(1)
        parts = [] if m.group(2) == "no vehicle within range" else m.group(2).split("; ")
        merging = [_object(part, 300 + k) for k, part in enumerate(parts)]
    lead = obstacle = None
    lead_s = next((s for s in sentences if s.startswith(("Lead vehicle: ", "The lead vehicle is "))), None)
    if lead_s is not None:
        lead = _object(lead_s, 100)
    obs_s = next((s for s in sentences if s.startswith(("Farther ahead, ", "The lead is an obstacle: "))), None)
    stop_need = None
    if obs_s is not None:
        obstacle = lead if obs_s.startswith("The lead") else _object(obs_s, 101)
        if obstacle is None:
            raise DescriptionParseError("'The lead is an obstacle' without a lead sentence")
        stop_need = 0.0 if "ego is standing still" in obs_s else (
            math.inf if "more than any car can brake" in obs_s else _num(r"needs (\d+(?:\.\d+)?) m/s²", obs_s))
        if obstacle is not lead:
            obstacle.closing_mps = speed  # D states no speed for it: a stationary obstacle
    light = None
    control = starts.get("Traffic control")
    if control is not None:
        m = re.match(r"Traffic control: (?:a stop sign|an? (red|yellow|green) traffic light), (\d+) m ahead", control)
        if m is None:
            raise DescriptionParseError(f"unreadable traffic control {control!r}")
        need = 0.0
        if "more than any car can brake" in control:
            need = math.inf
        elif "needs" in control:
            need = _num(r"needs (\d+(?:\.\d+)?) m/s²", control)
        light = LightFact(m.group(1) or "stop", float(m.group(2)), need)
    return SceneFacts(
        ego_speed_mps=speed, speed_limit_mps=_num(r"the speed limit is (\d+(?:\.\d+)?) m/s", text), command=command,
        stopping_distance_m=_num(r"ego stops within (\d+) m", text, 0.0), max_brake_mps2=max_brake,
        stop_margin_m=margin, lead=lead, obstacle=obstacle, stop_need_mps2=stop_need, left=left, right=right,
        crossing=items("Crossing traffic"), oncoming=items("Oncoming traffic"),
        stationary=items("Also stationary"), light=light, lane_change_under_way=_lane_change(text),
        follower=follower, merge_side=merge_side, merging=merging)


def _lane_change(text: str) -> int:
    """-1 / +1 when D says the ego is changing lanes to the left / right (under way), else 0."""
    m = re.search(r"\bEgo is changing lanes to the (left|right) \(under way\)\.", text)
    return 0 if m is None else (-1 if m.group(1) == "left" else 1)
