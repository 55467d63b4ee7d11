"""Does the image show what D states? The objects the scene description D names, whether each is drawn in the
record's image, and the share drawn over a bank (``stats.json["quality"]["view_coverage"]``).

:func:`log_extras` runs where the log is at hand (the bank builder, per record) and stores in
``Experience.extras`` what the bank-level checks need: each D-named object with the share of it drawn
(:func:`workbench.sim.view.drawn_fraction` with the episode's camera entry, ``episode.json`` ``extras.cameras.BEV``;
a log without one: its own 2-D boxes, the best visibility over its cameras), the object deciding a yield, and the
policy's logged decision. :func:`view_coverage` aggregates them.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from workbench.agent.facts import SceneFacts
from workbench.agent.memory import Experience
from workbench.logs.schema import META_ACTIONS, Episode, Frame
from workbench.sim.view import CAMERA, DRAWN_FRACTION, drawn_fraction

MIN_DRAWN_SHARE = 0.99
_YIELD_RULES = ("yield", "yield_stop")


def log_extras(ep: Episode, frame: Frame, facts: SceneFacts | None) -> dict:
    """What the checks need from a record's log, for ``Experience.extras``: ``logged_decision`` (the policy's
    meta-action, when the log has one), ``d_objects`` (each object D names: role, track id, the share of it
    drawn) and ``d_conflict`` (the track id of the crossing / oncoming vehicle that passes closest soonest)."""
    out: dict = {}
    if isinstance(frame.extras.get("decision"), str) and frame.extras["decision"] in META_ACTIONS:
        out["logged_decision"] = frame.extras["decision"]
    if facts is None:
        return out
    camera = (ep.extras.get("cameras") or {}).get(CAMERA)
    by_id = {o.track_id: o for o in frame.objects}

    def drawn(o) -> float:
        if isinstance(camera, dict) and o.box is not None:
            return drawn_fraction(frame, o, camera)
        return max((b.visibility or 0.0 for b in o.boxes_2d.values()), default=0.0)  # a camera log's own boxes
    out["d_objects"] = [{"role": role, "id": o.track_id, "drawn": round(drawn(by_id[o.track_id]), 3)}
                        for role, o in facts.named() if o.track_id in by_id]
    conflict = facts.nearest_conflict()
    out["d_conflict"] = None if conflict is None else conflict.track_id
    return out


def view_coverage(exps: Sequence[Experience], min_share: float = MIN_DRAWN_SHARE) -> dict:
    """Share of the objects D names that are drawn (``extras.d_objects``), per role, per frame, and of the
    object deciding a yield."""
    rows = [e for e in exps if "d_objects" in e.extras and e.origin != "reflection"]
    if not rows:
        return {"records": 0, "ok": True, "skipped": "records carry no extras.d_objects (log_extras)"}
    per: dict[str, list[int]] = {}
    frames_all = 0
    yields = Counter()
    for e in rows:
        objs = e.extras["d_objects"]
        for o in objs:
            per.setdefault(o["role"], [0, 0])[0] += o["drawn"] >= DRAWN_FRACTION
            per[o["role"]][1] += 1
        frames_all += all(o["drawn"] >= DRAWN_FRACTION for o in objs)
        rule = e.teacher.get("rule_id")
        if rule in _YIELD_RULES:
            hit = [o for o in objs if o["id"] == e.extras.get("d_conflict")]
            yields[(rule, "n")] += 1
            yields[(rule, "drawn")] += bool(hit) and hit[0]["drawn"] >= DRAWN_FRACTION
    named, drawn = sum(n for _, n in per.values()), sum(k for k, _ in per.values())
    share = round(drawn / named, 4) if named else 1.0
    return {"records": len(rows), "named": named, "drawn": share, "ok": share >= min_share, "min_share": min_share,
            "frames_all_drawn": round(frames_all / len(rows), 4),
            "per_role": {r: round(k / n, 4) for r, (k, n) in sorted(per.items())},
            "yield_object_drawn": {r: round(yields[(r, "drawn")] / yields[(r, "n")], 4)
                                   for r in _YIELD_RULES if yields[(r, "n")]}}
