"""Teachers write the reasoning R (and the decision S when no expert label exists) of a memory experience.

The interface every teacher implements (the analytic one here, the LLM endpoint one in
``workbench.agent.teacher_llm``, the LeapAD importer in ``workbench.builders.memory.leapad``)::

    class Teacher(Protocol):
        name: str
        def teach(self, batch: list[TeachRequest]) -> list[TeachResult]: ...

``teach`` returns exactly one :class:`TeachResult` per request, in order. A teacher never raises for a single
bad answer: it returns ``failed=True`` (with ``raw`` holding what it got) and the bank builder records it in
``Experience.teacher`` and ``stats.json``. It raises :class:`~workbench.errors.ConfigError` for a bad config
and :class:`~workbench.errors.WorkbenchError` when it cannot work at all (endpoint down for every retry).

When ``TeachRequest.expert_decision`` is given, a teacher must keep it as the decision (it only explains it:
the memory builder's ``teacher_mode=explain_expert``); when it is ``None`` (the default ``teacher_mode=decide``)
the teacher chooses the decision itself, and the builder keeps the expert's action apart
(``Experience.expert_action``).

The analytic teacher (:class:`AnalyticTeacher`) needs no model. When it decides, it applies the slow system's
rule table (:mod:`workbench.agent.rules`) to the request's scene facts (``TeachRequest.facts``, a
``SceneFacts``; built from ``objects`` when absent): S is the rule's action, R its reasoning. When it explains
an expert label it keeps the older behaviour: it looks at the critical objects (ego frame: x forward, y left,
metres), the ego speed (m/s) and the navigation command, picks the governing traffic rule
(``vocabulary.TRAFFIC_RULES``) and fills a template (:meth:`AnalyticTeacher.decide` documents the priority it
explains with).
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from workbench.agent.facts import facts_from_frame
from workbench.agent.rules import decide as decide_by_table
from workbench.agent.scene import light_state
from workbench.agent.vocabulary import ACTION_WORDS, META_ACTIONS, OBSTACLES, TRAFFIC_RULES, VEHICLES, VRUS
from workbench.config import from_dict
from workbench.errors import ConfigError
from workbench.logs.schema import Ego, Frame, Object


@dataclass
class TeachRequest:
    """What a teacher sees about one frame.

    ``objects`` are the critical objects (ego frame, metres) the description D was rendered from; an LLM
    teacher may ignore them and read ``description`` + ``ego_text`` only. ``expert_decision`` is the label
    from the expert controls / trajectory (one of ``META_ACTIONS``) or ``None`` when the source has none.
    """

    id: str  # the experience id (for error messages and caching)
    description: str  # D
    ego_text: str  # "Your current speed is X m/s ..., navigation: ..."
    objects: list[Object] = field(default_factory=list)
    expert_decision: str | None = None
    speed_mps: float = 0.0  # ego speed, m/s
    command: str | None = None  # one of NAV_COMMANDS
    speed_limit_mps: float | None = None  # when the source knows it
    crashed: bool = False  # the frame is (or leads to) an accident; reflection requests set it
    facts: Any = None  # the frame's workbench.agent.facts.SceneFacts (what D states), when known
    context: dict[str, Any] = field(default_factory=dict)  # anything else (e.g. reflection history)


@dataclass
class TeachResult:
    """One teacher answer. ``decision`` is one of ``META_ACTIONS`` (``None`` only when ``failed``)."""

    reasoning: str
    decision: str | None
    failed: bool = False
    raw: str = ""  # the teacher's raw text (LLM output); the analytic teacher leaves it empty
    rule: str | None = None  # key of TRAFFIC_RULES the reasoning cites, when known
    error: str | None = None  # why it failed
    rule_id: str | None = None  # the row of the rule table that decided (workbench.agent.rules), when one did


@runtime_checkable
class Teacher(Protocol):
    """Anything with a ``name`` and a batched ``teach``; see the module docstring for the contract."""

    name: str

    def teach(self, batch: list[TeachRequest]) -> list[TeachResult]: ...


@dataclass
class AnalyticTeacherConfig:
    """Thresholds of the analytic teacher (metres, seconds, m/s)."""

    safe_headway_s: float = 2.0  # time gap to the lead vehicle below which we decelerate
    min_gap_m: float = 5.0  # below this gap to a vehicle ahead we stop (if it is slow) or decelerate
    stop_distance_m: float = 12.0  # a red light / stop sign / pedestrian / crossing vehicle nearer than this -> STOP
    yield_distance_m: float = 25.0  # a vehicle crossing the path nearer than this -> DC (STOP within stop_distance_m)
    attention_distance_m: float = 40.0  # hazards farther than this are ignored
    lane_half_width_m: float = 1.75  # |y| below this counts as "in my lane" when lane_relation is unknown
    vru_entry_horizon_s: float = 3.0  # a pedestrian/cyclist reaching the lane within this time counts as in it
    side_clear_m: float = 10.0  # a lane change needs no vehicle within this |x| in the target lane
    default_speed_limit_mps: float = 13.9  # 50 km/h, used when the request has none
    cruise_fraction: float = 0.9  # below this fraction of the limit on a clear road -> AC
    slow_object_mps: float = 1.0  # a lead vehicle slower than this counts as stopped
    # R of the rule table (teacher_mode decide): cited (the deciding rule's facts) | checklist (each check up to
    # the deciding one with its verdict; agent/checklist.py: what the from-scratch CPU LLM learns from) | quoted
    # (the checklist citing D's own phrases, so every copied number follows the words it follows in D) |
    # quoted_first (those phrases, then each check's verdict read off them) | stepwise (quoted_first, the lead's
    # numbers each compared with its threshold before the lead verdict) | verdicts
    # (the checklist's verdicts without their numbers)
    reasoning: str = "cited"


def _x(o: Object) -> float:
    return o.box.center[0] if o.box is not None else (o.distance or math.inf)


def _y(o: Object) -> float:
    return o.box.center[1] if o.box is not None else 0.0


def _dist(o: Object) -> float:
    if o.distance is not None:
        return o.distance
    if o.box is not None:
        return math.hypot(o.box.center[0], o.box.center[1])
    return math.inf


def _speed(o: Object) -> float:
    return math.hypot(*o.velocity)


def _name(o: Object) -> str:
    return o.category.replace("_", " ")


class AnalyticTeacher:
    """Rule-based teacher: decision by a fixed priority of traffic rules, reasoning from templates."""

    name = "analytic"

    def __init__(self, cfg: AnalyticTeacherConfig | None = None):
        self.cfg = cfg or AnalyticTeacherConfig()

    # -- object geometry ---------------------------------------------------------------------------------
    def _in_lane(self, o: Object) -> bool:
        if o.lane_relation is not None:
            return o.lane_relation in ("ego_lane", "crossing")
        return abs(_y(o)) < self.cfg.lane_half_width_m

    def _entering(self, o: Object) -> bool:
        """Beside the lane and moving towards it fast enough to be in it within ``vru_entry_horizon_s``."""
        y, vy = _y(o), o.velocity[1]
        w = self.cfg.lane_half_width_m
        if o.lane_relation not in (None, "crossing") or abs(y) < w or y * vy >= 0 or abs(vy) < 0.3:
            return False
        return (abs(y) - w) / abs(vy) <= self.cfg.vru_entry_horizon_s

    def _ahead(self, o: Object) -> bool:
        return 0.0 < _x(o) <= self.cfg.attention_distance_m

    def _side_lane(self, o: Object, side: str) -> bool:
        if o.lane_relation is not None:
            return o.lane_relation == f"{side}_lane"
        y = _y(o)
        w = self.cfg.lane_half_width_m
        return w <= y < 3 * w if side == "left" else -3 * w < y <= -w

    def _lane_blocked(self, objects: list[Object], side: str) -> Object | None:
        for o in objects:
            if o.category in VEHICLES + VRUS + OBSTACLES and self._side_lane(o, side) \
                    and abs(_x(o)) < self.cfg.side_clear_m:
                return o
        return None

    # -- hazards -----------------------------------------------------------------------------------------
    def hazards(self, req: TeachRequest) -> dict[str, Object | None]:
        """The nearest object per hazard kind: red_light, stop_sign, pedestrian, crossing (a vehicle crossing the
        path within ``yield_distance_m``, ``lane_relation == "crossing"``), lead (vehicle or static in the lane)."""
        out: dict[str, Object | None] = {"red_light": None, "stop_sign": None, "pedestrian": None, "crossing": None,
                                         "lead": None}
        for o in sorted(req.objects, key=_dist):
            if not self._ahead(o):
                continue
            attrs = set(o.attributes)
            if o.category == "traffic_light" and light_state(o) in ("red", "yellow"):
                out["red_light"] = out["red_light"] or o
            elif o.category == "stop_sign" or (o.category == "traffic_sign" and "traffic_sign.stop" in attrs):
                out["stop_sign"] = out["stop_sign"] or o
            elif o.category in VRUS and (self._in_lane(o) or self._entering(o)):
                out["pedestrian"] = out["pedestrian"] or o
            elif o.category in VEHICLES and o.lane_relation == "crossing":
                if _dist(o) <= self.cfg.yield_distance_m:
                    out["crossing"] = out["crossing"] or o
            elif o.category in VEHICLES + OBSTACLES and self._in_lane(o):
                out["lead"] = out["lead"] or o
        return out

    def decide(self, req: TeachRequest) -> tuple[str, str, Object | None]:
        """Pick ``(decision, rule, governing object)`` by this priority (first match wins):

        1. red/yellow light ahead: STOP within ``stop_distance_m`` (or when already slow, < 1 m/s), else DC;
        2. stop sign ahead: same;
        3. pedestrian / cyclist / animal in the path, or beside it and moving in (reaching the lane within
           ``vru_entry_horizon_s``): STOP within ``stop_distance_m``, else DC;
           a vehicle crossing the path within ``yield_distance_m``: the same (rule ``yield_crossing``);
        4. vehicle or obstacle ahead in lane: gap < ``min_gap_m`` -> STOP if it is (nearly) stopped, else DC;
           time gap (gap / own speed) < ``safe_headway_s`` -> DC;
        5. navigation command CHANGE_LANE_LEFT/RIGHT: LCL/LCR when the target lane is clear, else DC;
        6. speed above the limit -> DC; below ``cruise_fraction`` of it -> AC; otherwise IDLE. Without a known
           limit (``speed_limit_mps`` None) ``default_speed_limit_mps`` is assumed, and the reasoning says so.
        """
        c = self.cfg
        hz = self.hazards(req)
        v = max(req.speed_mps, 0.0)
        for kind, rule in (("red_light", "red_light"), ("stop_sign", "stop_sign"), ("pedestrian", "yield_pedestrian"),
                           ("crossing", "yield_crossing")):
            o = hz[kind]
            if o is not None:
                return ("STOP" if _dist(o) <= c.stop_distance_m or v < 1.0 else "DC"), rule, o
        lead = hz["lead"]
        if lead is not None:
            gap = max(_x(lead) - (lead.box.size[0] / 2 if lead.box is not None else 0.0), 0.0)
            if gap < c.min_gap_m:
                return ("STOP" if _speed(lead) < c.slow_object_mps else "DC"), "safe_gap", lead
            if v > 0.1 and gap / v < c.safe_headway_s:
                return "DC", "safe_gap", lead
        if req.command in ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"):
            side = "left" if req.command == "CHANGE_LANE_LEFT" else "right"
            blocker = self._lane_blocked(req.objects, side)
            if blocker is None:
                return ("LCL" if side == "left" else "LCR"), "safe_lane_change", None
            return "DC", "safe_lane_change", blocker
        limit = req.speed_limit_mps or c.default_speed_limit_mps
        if v > limit:
            return "DC", "speed_limit", None
        if v < c.cruise_fraction * limit:
            return "AC", "speed_limit", None
        return "IDLE", "keep_lane", None

    # -- reasoning ---------------------------------------------------------------------------------------
    def _describe(self, o: Object) -> str:
        d = _dist(o)
        where = "ahead" if abs(_y(o)) < self.cfg.lane_half_width_m else ("ahead on the left" if _y(o) > 0 else "ahead on the right")
        moving = "stopped" if _speed(o) < self.cfg.slow_object_mps else f"moving at {_speed(o):.1f} m/s"
        if o.lane_relation == "crossing":
            where += ", crossing my path"
        if o.category == "traffic_light":
            state = light_state(o)
            return f"a {state + ' ' if state else ''}traffic light {d:.0f} m {where}"
        if o.category in OBSTACLES or o.category in ("stop_sign", "traffic_sign"):
            return f"a {_name(o)} {d:.0f} m {where}"
        return f"a {_name(o)} {d:.0f} m {where}, {moving}"

    def explain(self, req: TeachRequest, decision: str, rule: str, obj: Object | None) -> str:
        """Reasoning text for ``decision``: what matters, the rule, and why the action follows."""
        v = req.speed_mps
        parts: list[str] = []
        if decision in ("LCL", "LCR"):
            side = "left" if decision == "LCL" else "right"
            lead = self.hazards(req)["lead"]
            if req.command == ("CHANGE_LANE_LEFT" if side == "left" else "CHANGE_LANE_RIGHT"):
                parts.append(f"The navigation asks me to change to the {side} lane.")
            elif lead is not None:
                parts.append(f"I want to pass {self._describe(lead)}.")
            blocker = self._lane_blocked(req.objects, side)
            parts.append(f"The {side} lane is clear beside and behind me." if blocker is None
                         else f"The {side} lane has {self._describe(blocker)}, so I change with care.")
        elif obj is not None:
            parts.append(f"The key object is {self._describe(obj)}.")
        elif rule == "smooth_speed":
            parts.append("The road ahead is clear, so I pick up speed with the traffic flow." if decision == "AC"
                         else "No critical object is close; I ease off to match the road and traffic ahead.")
        else:
            parts.append("No object ahead requires a reaction." if decision in ("AC", "IDLE")
                         else "No critical object is close.")
        parts.append(f"My speed is {v:.1f} m/s.")
        if rule == "safe_gap" and obj is not None and v > 0.1:
            parts.append(f"The time gap is about {max(_x(obj), 0.0) / v:.1f} s.")
        if rule == "speed_limit":
            if req.speed_limit_mps:
                parts.append(f"The speed limit is {req.speed_limit_mps:.1f} m/s.")
            else:
                parts.append(f"No speed limit is known; I assume {self.cfg.default_speed_limit_mps:.1f} m/s.")
        parts.append(f"Rule: {TRAFFIC_RULES[rule]}")
        parts.append(f"Therefore I should {ACTION_WORDS[decision]} ({decision}).")
        return " ".join(parts)

    def teach_one(self, req: TeachRequest) -> TeachResult:
        if req.expert_decision is None:
            return self._decide_by_rules(req)
        decision, rule, obj = self.decide(req)
        if req.expert_decision is not None:
            if req.expert_decision not in META_ACTIONS:
                return TeachResult("", None, failed=True, error=f"expert decision {req.expert_decision!r} "
                                   f"is not one of {META_ACTIONS}")
            if req.expert_decision != decision:
                # Keep the expert label; explain it by the rule that fits the expert action best.
                decision = req.expert_decision
                rule, obj = self._rule_for(req, decision, rule, obj)
        return TeachResult(self.explain(req, decision, rule, obj), decision, rule=rule)

    def _decide_by_rules(self, req: TeachRequest) -> TeachResult:
        """S and R from the rule table on the request's facts (or facts of its objects)."""
        facts = req.facts
        if facts is None:
            frame = Frame(req.id, 0, 0, ego=Ego(speed=req.speed_mps, velocity=(req.speed_mps, 0.0)),
                          command=req.command, objects=list(req.objects),
                          extras={} if req.speed_limit_mps is None else {"speed_limit_mps": req.speed_limit_mps})
            facts = facts_from_frame(frame)
        d = decide_by_table(facts, reasoning=self.cfg.reasoning)
        return TeachResult(d.reasoning, d.action, rule=d.traffic_rule, rule_id=d.rule_id)

    def _rule_for(self, req: TeachRequest, decision: str, rule: str, obj: Object | None) -> tuple[str, Object | None]:
        """The rule (and object) that best explains an expert decision the teacher would not have chosen."""
        hz = self.hazards(req)
        limit = req.speed_limit_mps or self.cfg.default_speed_limit_mps
        if decision in ("STOP", "DC"):
            for kind, r in (("red_light", "red_light"), ("stop_sign", "stop_sign"), ("pedestrian", "yield_pedestrian"),
                            ("crossing", "yield_crossing"), ("lead", "safe_gap")):
                if hz[kind] is not None:
                    return r, hz[kind]
            crossing = [o for o in req.objects if o.category in VEHICLES and o.lane_relation == "crossing"
                        and self._ahead(o)]
            if crossing:  # beyond yield_distance_m for the teacher's own choice, but what the expert reacts to
                return "yield_crossing", min(crossing, key=_dist)
            if req.speed_mps > limit:
                return "speed_limit", None
            near = [o for o in req.objects if o.category in VEHICLES and abs(_x(o)) < self.cfg.side_clear_m]
            if near:
                return "safe_gap", min(near, key=_dist)
            # "keep lane" would contradict a change of speed: cite the smooth-speed rule instead.
            return ("smooth_speed" if decision == "DC" else "keep_lane"), None
        if decision in ("LCL", "LCR"):
            return "safe_lane_change", None
        if decision == "AC":
            # Accelerating above the (possibly assumed) limit is not explained by the limit.
            return ("speed_limit" if req.speed_mps < limit else "smooth_speed"), None
        return "keep_lane", hz["lead"]

    def teach(self, batch: list[TeachRequest]) -> list[TeachResult]:
        return [self.teach_one(r) for r in batch]


#: Teacher names known to ``get_teacher``: name -> "module:Class" (imported lazily).
TEACHERS: dict[str, str] = {
    "analytic": "workbench.agent.teachers:AnalyticTeacher",
    "llm": "workbench.agent.teacher_llm:LLMTeacher",
}


def get_teacher(name: str, cfg: Any = None) -> Teacher:
    """Build a teacher by name. ``cfg`` is the teacher's own config object (or ``None`` for its defaults).

    ``"analytic"`` -> :class:`AnalyticTeacher` (``cfg``: :class:`AnalyticTeacherConfig` or a dict of its fields);
    ``"llm"`` -> ``workbench.agent.teacher_llm.LLMTeacher(cfg)``, imported only when asked for.
    """
    if name not in TEACHERS:
        raise ConfigError(f"unknown teacher {name!r}; known: {sorted(TEACHERS)} (LeapAD import is `teacher=import`, "
                          "handled by the memory builder, not a teacher)")
    if name == "analytic":
        if isinstance(cfg, dict):
            cfg = from_dict(AnalyticTeacherConfig, cfg, "teacher")
        return AnalyticTeacher(cfg)
    module, cls = TEACHERS[name].split(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise ConfigError(f"teacher {name!r} is not available: cannot import {module} ({e})") from None
    return getattr(mod, cls)(cfg) if cfg is not None else getattr(mod, cls)()
