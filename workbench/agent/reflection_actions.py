"""What would have avoided an accident: the collision object, the safe action of a queued frame, the braking
physics (required deceleration on the logged future) and the replay search with its robustness test behind the
corrected memories of :mod:`workbench.agent.reflection` (its module docstring, points 3 and 4, states the rules).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from workbench.agent.facts import FactsConfig, SceneFacts, facts_from_frame, object_fact, time_gap_s
from workbench.agent.memory_config import ReflectionConfig
from workbench.agent.rules import RuleConfig
from workbench.agent.vocabulary import VRUS
from workbench.logs.schema import Frame, Object


def _clearance(o: Object) -> float:
    """Box-to-box clearance (m) between ``o`` and an ego box of 4.8 x 2.0 m at the origin."""
    if o.box is None:
        return o.distance if o.distance is not None else math.inf
    dx = max(abs(o.box.center[0]) - o.box.size[0] / 2 - 2.4, 0.0)
    dy = max(abs(o.box.center[1]) - o.box.size[1] / 2 - 1.0, 0.0)
    return math.hypot(dx, dy)


def collision_object(frame: Frame) -> Object | None:
    """The object hit in the crash frame: ``extras["collision_track_id"]``, else the nearest object marked
    ``vehicle.crashed`` (the simulator marks the other party so), else the object with the least clearance."""
    tid = frame.extras.get("collision_track_id")
    if tid is not None:
        for o in frame.objects:
            if o.track_id == str(tid):
                return o
    located = [o for o in frame.objects if o.box is not None or o.distance is not None]
    marked = [o for o in located if "vehicle.crashed" in o.attributes]
    pool = marked or located
    return min(pool, key=_clearance) if pool else None


#: How cautious a meta-action is for a hazard in the path (an original at least this cautious is kept).
_CAUTION = {"AC": 0, "IDLE": 1, "LCL": 1, "LCR": 1, "DC": 2, "STOP": 3}
_EGO_HALF_LENGTH_M = 2.4


def safe_action(frame: Frame, obj: Object | None, original: str | None, cfg: ReflectionConfig) -> tuple[str, str, str]:
    """``(decision, rule, why)``: the action that would have avoided the collision (``reflection``
    module docstring).

    Returns ``original`` itself (with an empty ``why``) when the original was already the safe choice.
    """
    v = max(frame.ego.speed, 0.0)
    if obj is None or obj.box is None:
        new, rule, why = ("DC" if v > 0.5 else "STOP"), "safe_gap", "A collision risk ahead is not yet visible, so I keep a margin"
        return _keep_cautious(original, new, rule, why)
    x, y = obj.box.center[0], obj.box.center[1]
    half_len = obj.box.size[0] / 2
    noun = obj.category.replace("_", " ")
    rule = "yield_pedestrian" if obj.category in VRUS else "safe_gap"
    off_lane = abs(y) > cfg.lane_half_width_m
    if original in ("LCL", "LCR") and off_lane and (y > 0) == (original == "LCL"):
        side = "left" if y > 0 else "right"
        return "IDLE", "safe_lane_change", f"The {noun} {abs(x):.0f} m {'ahead' if x > 0 else 'beside me'} on the " \
                                           f"{side} occupies the target lane"
    need = v * v / (2 * cfg.comfort_decel_mps2) + cfg.margin_m
    if x - half_len > _EGO_HALF_LENGTH_M:  # ahead
        if off_lane:
            gap = _clearance(obj)
            where = f"{gap:.0f} m ahead on the {'left' if y > 0 else 'right'}, in the path I am about to take"
            if rule == "safe_gap":  # a vehicle off my lane that I later hit entered my path
                rule = "yield_crossing"
        else:
            gap = max(x - half_len, 0.0)
            where = f"{gap:.0f} m ahead in my lane"
        if gap <= need:
            return _keep_cautious(original, "STOP", rule,
                                  f"The {noun} is {where}, within my stopping distance of {need:.0f} m")
        if gap <= cfg.stop_distance_m:
            return _keep_cautious(original, "STOP", rule,
                                  f"The {noun} is {where}, closer than {cfg.stop_distance_m:.0f} m")
        return _keep_cautious(original, "DC", rule, f"The {noun} is {where} and I am closing in")
    if x + half_len < -_EGO_HALF_LENGTH_M:  # behind
        gap = max(-(x + half_len) - _EGO_HALF_LENGTH_M, 0.0)
        follower_speed = math.hypot(*obj.velocity)
        if original in ("DC", "STOP") and gap <= follower_speed * cfg.follower_headway_s + cfg.margin_m:
            return "IDLE", "keep_lane", f"The {noun} {gap:.0f} m behind me cannot stop if I brake"
        return original or "IDLE", "keep_lane", ""
    return _keep_cautious(original, "DC", rule, f"The {noun} beside me is too close to my path")


def _keep_cautious(original: str | None, new: str, rule: str, why: str) -> tuple[str, str, str]:
    if original is not None and _CAUTION.get(original, -1) >= _CAUTION[new]:
        return original, rule, ""
    return new, rule, why


def _world_xy(frame: Frame, obj: Object) -> tuple[float, float]:
    """World (x, y) of an object's box centre from the ego pose of its frame."""
    h = frame.ego.heading
    x, y = obj.box.center[0], obj.box.center[1]
    return (frame.ego.position[0] + x * math.cos(h) - y * math.sin(h),
            frame.ego.position[1] + x * math.sin(h) + y * math.cos(h))


def _object_track(frames: list[Frame], j: int, crash: int, tid: str) -> list[tuple[float, float]]:
    """(t - t_j in s, bumper gap along the heading of frame j in m) of track ``tid`` from frame j to the crash."""
    f0 = frames[j]
    h = f0.ego.heading
    out = []
    for f in frames[j:crash + 1]:
        o = next((o for o in f.objects if o.track_id == tid and o.box is not None), None)
        if o is None:
            continue
        wx, wy = _world_xy(f, o)
        along = (wx - f0.ego.position[0]) * math.cos(h) + (wy - f0.ego.position[1]) * math.sin(h)
        out.append(((f.timestamp_us - f0.timestamp_us) / 1e6, along - o.box.size[0] / 2 - _EGO_HALF_LENGTH_M))
    return out


def _ego_travel(v: float, a: float, t: float) -> float:
    t_stop = v / a if a > 0 else math.inf
    return v * t - a * t * t / 2 if t < t_stop else v * v / (2 * a)


def braking_avoids(v_mps: float, track: list[tuple[float, float]], decel_mps2: float) -> bool:
    """Whether braking at ``decel_mps2`` from now keeps a positive gap to an object moving as ``track`` (then
    standing at its last position: the crash)."""
    if not track:
        return False
    if any(gap - _ego_travel(v_mps, decel_mps2, t) <= 0 for t, gap in track):
        return False
    return track[-1][1] - _ego_travel(v_mps, decel_mps2, math.inf) > 0


def required_decel(v_mps: float, track: list[tuple[float, float]], max_mps2: float) -> float | None:
    """The least constant deceleration (m/s², 0.05 resolution) that avoids the object; None above ``max_mps2``."""
    if not braking_avoids(v_mps, track, max_mps2):
        return None
    lo, hi = 0.0, max_mps2
    while hi - lo > 0.05:
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if braking_avoids(v_mps, track, mid) else (mid, hi)
    return round(hi, 2)


def avoiding_action(frames: list[Frame], j: int, crash: int, tid: str | None, original: str | None,
                    cfg: ReflectionConfig) -> tuple[str, str, dict] | None:
    """``(action, rule_id, physics)`` that would have avoided the collision from queued frame ``j``
    (``reflection`` module docstring), or None when the object is not seen there or nothing would
    have avoided it."""
    f = frames[j]
    obj = next((o for o in f.objects if o.track_id == tid and o.box is not None), None) if tid else None
    if obj is None:
        return None
    of = object_fact(obj, f)
    facts = facts_from_frame(f)
    v = facts.ego_speed_mps
    if not _stated(facts, tid):
        return None  # D does not state it (out of range): a correction could not cite it
    toward = original in ("LCL", "LCR") and of.lane in ("left_lane", "right_lane") and \
        (of.lane == "left_lane") == (original == "LCL")
    if of.position != "ahead" or toward:
        new, rule, why = safe_action(f, obj, original, cfg)
        return (new, "abort_lane_change" if rule == "safe_lane_change" else "keep_lane", {"why": why}) \
            if why else None
    if of.lane == "ego_lane":
        for side in ("left", "right"):
            tg = time_gap_s(of, v)
            if facts.lane(side).free and (tg is None or tg >= RuleConfig().evade_min_time_s):
                return ("LCL" if side == "left" else "LCR"), f"evade_{side}", {"lane_free": side}
    if of.lane != "ego_lane" and of.conflict_ttc_s is None:
        return None  # beside the path and, as D states, not on a collision course: no rule calls for braking
    need = required_decel(v, _object_track(frames, j, crash, tid), cfg.max_brake_mps2)
    if need is None:
        return None
    physics = {"required_decel_mps2": need, "max_brake_mps2": cfg.max_brake_mps2,
               "stopping_distance_m": round(v * v / (2 * cfg.max_brake_mps2), 1)}
    # STOP only where the rule table's own facts call for a standstill now (an obstacle that needs >= 2 m/s²),
    # so the corrected S agrees with what D states; farther out, slowing down (DC) is the correction.
    standing = facts.obstacle is not None and facts.obstacle.track_id == tid
    if standing and (facts.stop_need_mps2 or 0.0) >= RuleConfig().stop_brake_mps2:
        return "STOP", "obstacle_stop", physics
    return "DC", ("obstacle_approach" if standing else "headway"), physics


def _stated(facts: SceneFacts, tid: str) -> bool:
    """Whether D (``describe_facts``) names the object ``tid``."""
    return any(o.track_id == tid for _, o in facts.named())


# -------------------------------------------------------------------------------- replay-verified corrections

#: ``verify(frame_index, decision, *, then=None, hold_s=None) -> outcome``: the counterfactual replay of the
#: episode with ``decision`` at that frame (None: the logged one), held for the reaction time, then a stated
#: policy (``then`` / ``hold_s``: another continuation than the verifier's own), to the original crash time plus
#: a margin (``workbench.sim.replay.Verifier``). The outcome has at least ``collided`` (bool), ``min_gap_m``,
#: ``frames``, ``end`` and ``error`` (None, or why the replay could not answer).
Verify = Callable[..., Mapping[str, Any]]

#: A replayed avoidance counts only when it does not hinge on the replay's timing or on what the policy after it
#: happens to do: the decision keeps at least this box clearance (m) to the collision object (a near miss is luck,
#: not a lesson) ...
ROBUST_MIN_GAP_M = 1.0
#: ... and does so held this much (s) longer than ``replay_hold_s`` before the policy takes over, and held to the
#: end with no policy after it (:func:`robust_variants`). No shorter hold: at 2 Hz it hands back after a single
#: step to the logged policy, which may repeat its mistake at the next decision, one the 1 Hz queue leaves out.
ROBUST_LONGER_HOLD_S = 0.5


def observable(frame: Frame, tid: str | None, cfg: FactsConfig | None = None) -> bool:
    """Whether the collision object ``tid`` is in the frame's facts: logged there with a box and within the facts'
    range (``range_ahead_m`` of bumper gap ahead or beside, ``range_behind_m`` behind), whether or not D names
    it. A decision at a frame that does not show the object cannot have been chosen for it."""
    cfg = cfg or FactsConfig()
    obj = next((o for o in frame.objects if o.track_id == tid and o.box is not None), None) if tid else None
    if obj is None:
        return False
    of = object_fact(obj, frame)
    return of.gap_m <= (cfg.range_behind_m if of.position == "behind" else cfg.range_ahead_m)


def robust_variants(cfg: ReflectionConfig) -> list[dict]:
    """The continuations (``then``, ``hold_s``) a robust avoidance is replayed with besides the verifier's own:
    the hold :data:`ROBUST_LONGER_HOLD_S` longer, and the decision held to the end; none that repeats the own
    one (with ``replay_then=hold`` the hold time changes nothing)."""
    if cfg.replay_then == "hold":
        return []
    return [{"then": cfg.replay_then, "hold_s": cfg.replay_hold_s + ROBUST_LONGER_HOLD_S},
            {"then": "hold", "hold_s": cfg.replay_hold_s}]


def variant_words(variant: dict) -> str:
    """A robustness variant in words, for the correction's note and the reasons a replay is not robust."""
    return "held to the end" if variant["then"] == "hold" else f"held {variant['hold_s']:g} s"


def robustness(verify: Verify, frame_index: int, decision: str, outcome: Mapping[str, Any],
               cfg: ReflectionConfig) -> dict:
    """Whether ``decision``'s avoiding ``outcome`` at ``frame_index`` is robust (:data:`ROBUST_MIN_GAP_M`, then
    each of :func:`robust_variants`; the first failure ends the test): ``robust``, ``why`` not, the ``variants``
    replayed, each with its outcome, and an ``error`` of the replay."""
    gap = outcome.get("min_gap_m")
    if gap is not None and gap < ROBUST_MIN_GAP_M:
        return {"robust": False, "why": f"passes {gap:.2f} m from it", "variants": [], "error": None}
    done: list[dict] = []
    for var in robust_variants(cfg):
        out = dict(verify(frame_index, decision, **var))
        done.append({**var, **_brief(out)})
        if out.get("error"):
            return {"robust": False, "why": "", "variants": done, "error": out["error"]}
        g = out.get("min_gap_m")
        if out["collided"] or (g is not None and g < ROBUST_MIN_GAP_M):
            why = "collides" if out["collided"] else f"passes {g:.2f} m from it"
            return {"robust": False, "why": f"{variant_words(var)} it {why}", "variants": done, "error": None}
    return {"robust": True, "why": "", "variants": done, "error": None}


def replay_candidates(frames: list[Frame], j: int, crash: int, tid: str | None, original: str | None,
                      cfg: ReflectionConfig) -> tuple[list[tuple[str, str]], bool]:
    """(``(decision, rule_id)`` worth replaying at queued frame ``j``, whether D states the collision object
    there). The physics' own proposal first, then ``cfg.replay_candidates`` in order; a lane change only into a
    lane D states free (a correction must not contradict D). Where D does not state the object the candidates
    are still replayed, to tell an accident no decision avoids from one whose cause D does not show, but
    nothing is written there (a correction must cite what it avoids): their rule_id is ``unstated``."""
    f = frames[j]
    facts = facts_from_frame(f)
    stated = tid is not None and _stated(facts, tid)
    obj = next((o for o in f.objects if o.track_id == tid and o.box is not None), None) if stated else None
    of = object_fact(obj, f) if obj is not None else None
    out: list[tuple[str, str]] = []
    found = avoiding_action(frames, j, crash, tid, original, cfg) if stated else None
    if found is not None and found[0] != original:
        out.append((found[0], found[1]))
    for d in cfg.replay_candidates:
        if d == original or any(d == c for c, _ in out):
            continue
        side = {"LCL": "left", "LCR": "right"}.get(d)
        if side is not None and not facts.lane(side).free:
            continue
        out.append((d, "unstated" if of is None else _rule_id(d, side, of, facts, tid, original, f.ego.speed)))
    return out, stated


def _rule_id(d: str, side: str | None, of: Any, facts: SceneFacts, tid: str, original: str | None,
             v_mps: float) -> str:
    """The rule-table row a replayed decision corresponds to, judged on what D states (an evasion only while
    the object is at least ``evade_min_time_s`` away, as the obstacle rule says; yielding only to an object on
    a collision course; other braking is margin)."""
    in_path = of.lane == "ego_lane" and of.position == "ahead"
    if side is not None:
        tg = time_gap_s(of, v_mps)
        evade = in_path and (tg is None or tg >= RuleConfig().evade_min_time_s)
        return f"evade_{side}" if evade else "safe_lane_change"
    if d in ("DC", "STOP"):
        standing = facts.obstacle is not None and facts.obstacle.track_id == tid
        return ("obstacle_stop" if standing and d == "STOP" else "obstacle_approach" if standing else
                "headway" if in_path else "yield" if of.conflict_ttc_s is not None else "margin")
    return "abort_lane_change" if original in ("LCL", "LCR") else "keep"


def replay_search(frames: list[Frame], j: int, crash: int, tid: str | None, original: str | None,
                  cfg: ReflectionConfig, verify: Verify) -> dict:
    """What the replay says of queued frame ``j``: ``control`` (the logged decision, held, then the stated
    policy), every candidate ``tried`` (an avoiding one with its ``robust`` test), the first that avoids the
    accident robustly (``found``: decision, rule_id, outcome, robustness; :func:`robustness`), the first that
    avoids it only in the one replay (``fragile``), whether the frame shows the object (``observable``), or an
    ``error``. A candidate counts only when the control collides: otherwise this frame's decision was not what
    led to the accident."""
    f = frames[j]
    cands, stated = replay_candidates(frames, j, crash, tid, original, cfg)
    res: dict = {"frame_index": f.index, "original": original, "stated": stated,
                 "observable": observable(f, tid), "control": None, "tried": [], "found": None, "fragile": None,
                 "error": None}
    if not cands:
        return res
    control = dict(verify(f.index, None))
    res["control"] = _brief(control)
    if control.get("error"):
        res["error"] = control["error"]
        return res
    if not control["collided"]:
        return res
    for d, rule_id in cands:
        out = dict(verify(f.index, d))
        tried = {"decision": d, **_brief(out)}
        res["tried"].append(tried)
        if out.get("error"):
            res["error"] = out["error"]
            return res
        if out["collided"]:
            continue
        rob = robustness(verify, f.index, d, out, cfg)
        tried["robust"] = {k: rob[k] for k in ("robust", "why", "variants")}
        if rob["error"]:
            res["error"] = rob["error"]
            return res
        if rob["robust"]:
            res["found"] = (d, rule_id, out, rob)
            break
        res["fragile"] = res["fragile"] or d
    return res


def _brief(outcome: Mapping[str, Any]) -> dict:
    return {k: outcome.get(k) for k in ("collided", "min_gap_m", "frames", "end", "crash_index")}
