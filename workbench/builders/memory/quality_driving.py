"""The driving checks of a memory bank's quality (``stats.json["quality"]``, :mod:`.quality` adds them up):
``decisions_follow_d``, ``lane_change_reversals``, ``executed_vs_decided`` and ``train_classes``, as the
docstring of :mod:`workbench.builders.memory.quality` states them."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from workbench.agent.memory import Experience
from workbench.agent.rules import decide
from workbench.builders.memory.description_parser import DescriptionParseError, parse_description
from workbench.logs.schema import META_ACTIONS
from workbench.sim.labels import BRAKE_FULL_MPS2, STOP_HORIZON_S

_LANE_CHANGES = ("LCL", "LCR")
MIN_TRAIN_SHARE = 0.03
_OPPOSITE = {"LCL": "LCR", "LCR": "LCL"}


def _scored(exps: Sequence[Experience]) -> list[Experience]:
    return [e for e in exps if e.decision is not None and e.origin != "reflection"]


def decisions_follow_d(exps: Sequence[Experience]) -> dict:
    """Does S follow the rule table from D's own text (module docstring)?"""
    rows = [e for e in _scored(exps) if e.extras.get("description_source", "template") == "template"]
    follows = rule_same = ruled = 0
    unparsed, misses = [], []
    per: dict[str, list[int]] = {}
    for e in rows:
        try:
            table = decide(parse_description(e.description))
        except DescriptionParseError as err:
            unparsed.append({"id": e.id, "error": str(err)[:120]})
            continue
        ok = table.action == e.decision
        follows += ok
        per.setdefault(e.decision, [0, 0])[0] += ok
        per[e.decision][1] += 1
        if e.teacher.get("rule_id"):
            ruled += 1
            rule_same += table.rule_id == e.teacher["rule_id"]
        if not ok and len(misses) < 5:
            misses.append({"id": e.id, "decision": e.decision, "table": table.action, "table_rule": table.rule_id})
    n = len(rows) - len(unparsed)
    if n == 0:
        return {"records": 0, "unparsed": len(unparsed), "ok": True, "skipped": "no template D to re-parse"}
    share = round(follows / n, 4)
    return {"records": n, "follows": share, "ok": share == 1.0, "unparsed": len(unparsed),
            "unparsed_examples": unparsed[:5], "rule_agreement": round(rule_same / ruled, 4) if ruled else None,
            "per_decision": {a: round(k / m, 4) for a, (k, m) in sorted(per.items())}, "mismatches": misses}


def _episodes(exps: Sequence[Experience]) -> dict[str, list[Experience]]:
    out: dict[str, list[Experience]] = {}
    for e in exps:
        if e.source_ref is not None and e.origin != "reflection":
            out.setdefault(f"{e.source_ref.source}/{e.source_ref.episode_id}", []).append(e)
    return {k: sorted(v, key=lambda e: e.source_ref.frame_index) for k, v in out.items()}


def _continues(e: Experience) -> bool:
    return str((e.teacher or {}).get("rule_id") or "").startswith("continue_")


def lane_change_reversals(exps: Sequence[Experience]) -> dict:
    """Lane changes undone at the very next record of the same episode, in S and in the executed label. In S a
    reversal counts where the teacher chose it: an S that continues the change D states under way (rule
    ``continue_*``) follows the driving policy, and where that policy (the expert's MOBIL) weaves it is
    counted in ``executed`` and in ``decision.followed``."""
    out: dict = {}
    for name, label in (("decision", lambda e: e.decision), ("executed", lambda e: e.expert_action)):
        changes, per_ep, followed = 0, Counter(), 0
        for ep, rows in _episodes(exps).items():
            labels = [label(e) for e in rows]
            changes += sum(x in _OPPOSITE for x in labels)
            flips = [b for a, b in zip(rows, rows[1:]) if _OPPOSITE.get(label(a)) == label(b)]
            chosen = [b for b in flips if name == "executed" or not _continues(b)]
            followed += len(flips) - len(chosen)
            per_ep[ep] = len(chosen)
        n = sum(per_ep.values())
        out[name] = {"lane_changes": changes, "reversals": n, "share": round(n / changes, 4) if changes else 0.0,
                     "episodes": dict(sorted((k, v) for k, v in per_ep.items() if v)[:10])}
        if name == "decision":
            out[name]["followed"] = followed
    out["ok"] = out["decision"]["reversals"] == 0
    return out


#: executed labels that carry out a decision besides its own: a DC that brings the ego to a standstill within
#: the STOP label's look-ahead (the next decisions stopping it) is labelled STOP, and it did decelerate
_EXECUTES = {"DC": {"DC", "STOP"}}
#: above this speed (m/s) not even full braking stands within the STOP label's look-ahead: a STOP from it is
#: labelled DC while the ego brakes towards the standstill
STOP_LABEL_MAX_MPS = STOP_HORIZON_S * BRAKE_FULL_MPS2


def _slowed(e: Experience, after: Experience | None) -> bool:
    """The ego is slower at the next record of its episode (the step the decision drove)."""
    return (after is not None and after.source_ref.frame_index == e.source_ref.frame_index + 1
            and len(e.ego_state) == 9 and len(after.ego_state) == 9 and after.ego_state[8] < e.ego_state[8])


def _too_fast_to_label_stop(e: Experience) -> bool:
    return len(e.ego_state) == 9 and e.ego_state[8] > STOP_LABEL_MAX_MPS


def executed_vs_decided(exps: Sequence[Experience], min_agreement: float = 0.5) -> dict:
    """Per decided action, how often the log's executed label (``expert_action``) carries it out, where the log
    has both the policy's decision (``extras.logged_decision``) and the label: the action itself, a label of
    :data:`_EXECUTES`, or, for a DC during a lane change (labelled LCL / LCR: DC keeps the target lane, and the
    label names the change under way), a slower ego at the next frame; for a STOP from above
    :data:`STOP_LABEL_MAX_MPS` (labelled DC: the standstill comes after the label's look-ahead), a slower ego at
    the next frame. ``confusion`` keeps the labels as they are."""
    conf: dict[str, Counter] = {}
    done: Counter = Counter()
    for rows in _episodes(exps).values():
        for e, after in zip(rows, [*rows[1:], None]):
            d = e.extras.get("logged_decision")
            if d not in META_ACTIONS or e.expert_action is None or e.decision is None:
                continue
            conf.setdefault(d, Counter())[e.expert_action] += 1
            done[d] += e.expert_action in _EXECUTES.get(d, {d}) or (
                d == "DC" and e.expert_action in _LANE_CHANGES and _slowed(e, after)) or (
                d == "STOP" and e.expert_action == "DC" and _too_fast_to_label_stop(e) and _slowed(e, after))
    if not conf:
        return {"records": 0, "ok": True, "skipped": "no record carries both a logged decision and a label"}
    per = {d: round(done[d] / sum(c.values()), 4) for d, c in sorted(conf.items())}
    return {"records": sum(sum(c.values()) for c in conf.values()), "per_decided_action": per,
            "ok": min(per.values()) >= min_agreement, "min_agreement": min_agreement,
            "confusion": {d: dict(sorted(c.items())) for d, c in sorted(conf.items())}}


def train_classes(exps: Sequence[Experience], min_share: float = MIN_TRAIN_SHARE) -> dict:
    """The decision histogram of the training split, and the actions below ``min_share`` of it."""
    counts = Counter(e.decision for e in exps if e.decision is not None and e.split == "train")
    n = sum(counts.values())
    shares = {a: round(counts.get(a, 0) / n, 4) if n else 0.0 for a in META_ACTIONS}
    low = [a for a in META_ACTIONS if shares[a] < min_share]
    return {"records": n, "counts": {a: counts.get(a, 0) for a in META_ACTIONS}, "shares": shares,
            "min_share": min_share, "below_min": low, "ok": n == 0 or not low}
