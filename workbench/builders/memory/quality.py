"""Checks every memory build writes into ``stats.json["quality"]``: are the records learnable and consistent?

* ``r_ends_in_s``: share of records whose R ends in ``(<S>).`` (must be 1.0).
* ``r_cites_absent``: share of records whose R cites a number or an object that D and the ego line do not contain (must be 0.0),
  with up to 5 ``examples``. :func:`unsupported_mentions` is the check: the traffic-rule sentences (``TRAFFIC_RULES``,
  stated in the system prompt) and the stepwise checklist's thresholds (``under 2 s``) are removed from R first; then every number in R must be a number of D; every
  object noun (``car``, ``traffic light`` ...) and every ``crashed`` / ``stopped`` qualifier with it must occur in D;
  every lane named (``left lane`` ...) must occur in D; and a noun with a distance in one clause of R
  (``a car 23 m ahead``) must have that distance in a clause of D naming that noun.
* ``heldout``: accuracy of predicting S on **held-out episodes** (``GroupKFold`` over episodes, up to 5 folds,
  scikit-learn) from (a) the navigation command alone (a decision tree on its one-hot), (b) D's structured facts
  (``facts``: a decision tree on ``extras["facts_vector"]``, ``agent.facts_vector.FACT_FEATURES``: the facts and the
  derived quantities the rules threshold on; ``facts_predicates``: the same plus ``extras["rule_predicates"]``,
  each rule row's condition on those facts, ``agent.rules.PREDICATE_FEATURES``, so the tree's splits can mirror
  the table's compound conditions; the analytic teacher's S is a function of them, so this approaches 1, short of
  it only by rules that fire in one held-out episode; single-threaded on purpose: OpenMP-based boosting stalls on
  a loaded machine), (c) TF-IDF of D + logistic regression, next to ``majority`` (the training
  folds' most common decision). Each with per-class recall. Reflection records are left out.
* ``lane_change_from_command``: can the command alone tell lane changes apart (:func:`lane_change_from_command`):
  held-out balanced accuracy (chance 0.5) on all records and on the discretionary ones (no lane-change command).
* ``teacher_expert``: where the expert's action is known, the share of agreement overall and per expert class,
  and the confusion ``{expert: {teacher: n}}``.
* ``decisions`` / ``rules``: the decision histogram (counts and shares) and the rule-table rows that decided.

Checks that can fail, each with ``ok`` and, when not ok, a line in ``warnings``:

* ``decisions_follow_d``: share of template-D records whose S is the rule table's decision on D's own text:
  :func:`~workbench.builders.memory.description_parser.parse_description` reads D back into facts,
  ``agent.rules.decide`` decides on them (all thresholds of the table, not a subset); ``rule_agreement`` compares
  the deciding row too. ok at 1.0. Reflection records (corrected on purpose) and VLM descriptions are left out.
* ``lane_change_reversals``: per episode, a lane change followed at the next record by the opposite one, for S
  and for the executed label (``expert_action``: the log's own meta-action when it has one). ok at 0 in S, where an
  S continuing a change D states under way is counted apart (``followed``: the driving policy's reversal).
* ``executed_vs_decided``: where the log has both, the frame's logged decision (``extras.logged_decision``, the
  policy's meta-action) against its executed ``meta_action`` label, per decided action (a STOP label, or a
  lane-change label with a slower ego, carries out a DC). ok when every decided action is executed at least
  half the time.
* ``train_classes``: the decision histogram of the training split; ok when every action is >= 3 %. With SFT
  rows (``fewshot.enabled``) ``train_classes["sft"]`` is the histogram of ``sft/train.jsonl`` after its per-class
  sampling (``fewshot.min_class_share``), and the warning for a rare action says its share there.
* ``view_coverage``: share of the objects D names that the image shows (``extras.d_objects``,
  :mod:`workbench.builders.memory.coverage`), per role, and whether the object that decides a ``yield`` /
  ``yield_stop`` is drawn. ok at >= 99 %.

``coverage.log_extras`` is what a record needs from its log for the last two (the bank builder stores it in
``Experience.extras``); records without it are skipped, saying so.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Sequence

import numpy as np

from workbench.agent.checklist import THRESHOLD_PHRASE_RE
from workbench.agent.memory import Experience
from workbench.agent.vocabulary import TRAFFIC_RULES
from workbench.builders.memory.coverage import view_coverage
from workbench.builders.memory.quality_driving import (
    MIN_TRAIN_SHARE,
    decisions_follow_d,
    executed_vs_decided,
    lane_change_reversals,
    train_classes,
)
from workbench.logs.schema import META_ACTIONS, NAV_COMMANDS

_NUM = re.compile(r"(?<![\w.])\d+(?:\.\d+)?")
_ACTION_END = re.compile(r"\((AC|DC|LCL|LCR|IDLE|STOP)\)\.?\s*$")
NOUNS = ("car", "truck", "bus", "trailer", "construction vehicle", "emergency vehicle", "motorcycle", "cyclist",
         "pedestrian", "animal", "traffic cone", "barrier", "debris", "traffic light", "traffic sign", "stop sign")
_NOUN_RE = re.compile(r"\b(?:(crashed|stopped) )?(" + "|".join(sorted(NOUNS, key=len, reverse=True)) + r")s?\b")
_LANE_RE = re.compile(r"\b(left|right|ego) lane\b")
_CLAUSE = re.compile(r";|\.(?=\s|$)")
_DIST = re.compile(r"(?<![\w.])(\d+) m\b")


def ends_in_decision(reasoning: str, decision: str | None) -> bool:
    m = _ACTION_END.search(reasoning or "")
    return decision is not None and m is not None and m.group(1) == decision


def _strip_rules(text: str) -> str:
    for r in TRAFFIC_RULES.values():
        text = text.replace(r, " ")
    return THRESHOLD_PHRASE_RE.sub(" ", text)  # the stepwise checklist's thresholds are the table's, as the rules


def unsupported_mentions(reasoning: str, description: str) -> list[str]:
    """What R cites that D does not contain (see the module docstring); empty when R is supported."""
    r, d = _strip_rules(reasoning).lower(), description.lower()
    missing = [f"number {n}" for n in sorted(set(_NUM.findall(r)) - set(_NUM.findall(d)))]
    d_nouns = {(q or "", n) for q, n in _NOUN_RE.findall(d)}
    for q, n in sorted(set(_NOUN_RE.findall(r))):
        if (q or "", n) not in d_nouns:
            missing.append(f"object {(q + ' ' if q else '') + n}")
    missing += [f"lane {x}" for x in sorted(set(_LANE_RE.findall(r)) - set(_LANE_RE.findall(d)))]
    d_clauses = _CLAUSE.split(d)
    for clause in _CLAUSE.split(r):
        for m in _NOUN_RE.finditer(clause):
            dist = _DIST.search(clause, m.end())
            if dist is None:
                continue
            noun, metres = m.group(2), dist.group(1)
            if not any(re.search(rf"\b{noun}\b", c) and re.search(rf"(?<![\w.]){metres} m\b", c) for c in d_clauses):
                missing.append(f"{noun} at {metres} m")
    return missing


def _recalls(y: Sequence[str], pred: Sequence[str]) -> dict[str, float]:
    out = {}
    for c in sorted(set(y)):
        idx = [i for i, t in enumerate(y) if t == c]
        out[str(c)] = round(sum(pred[i] == c for i in idx) / len(idx), 4)
    return out


def heldout_accuracy(exps: Sequence[Experience], max_folds: int = 5) -> dict:
    """Held-out-episode accuracy of S from the command, from D's facts and from D's text (module docstring)."""
    rows = [e for e in exps if e.decision is not None and e.source_ref is not None and e.origin != "reflection"]
    groups = [f"{e.source_ref.source}/{e.source_ref.episode_id}" for e in rows]
    folds = min(max_folds, len(set(groups)))
    if folds < 2 or len(set(e.decision for e in rows)) < 2:
        return {"skipped": f"needs >= 2 episodes and >= 2 decisions (have {len(set(groups))}, "
                           f"{len(set(e.decision for e in rows))})"}
    from sklearn.feature_extraction.text import TfidfVectorizer
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.tree import DecisionTreeClassifier

    y = np.array([e.decision for e in rows])
    cmd = np.array([[float(e.ego_state[k]) if len(e.ego_state) > k else 0.0 for k in range(len(NAV_COMMANDS))]
                    for e in rows])
    has_facts = all("facts_vector" in e.extras for e in rows)
    facts = np.array([e.extras["facts_vector"] for e in rows]) if has_facts else None
    has_preds = has_facts and all("rule_predicates" in e.extras for e in rows)
    facts_preds = np.array([e.extras["facts_vector"] + e.extras["rule_predicates"] for e in rows]) if has_preds \
        else None
    text = np.array([e.description for e in rows], dtype=object)
    preds: dict[str, np.ndarray] = {k: np.empty(len(rows), dtype=object) for k in (
        "majority", "command", "facts", "facts_predicates", "description_tfidf")}
    for train, test in GroupKFold(n_splits=folds).split(cmd, y, groups):
        preds["majority"][test] = Counter(y[train]).most_common(1)[0][0]
        preds["command"][test] = DecisionTreeClassifier(random_state=0).fit(cmd[train], y[train]).predict(cmd[test])
        if facts is not None:
            model = DecisionTreeClassifier(random_state=0).fit(facts[train], y[train])
            preds["facts"][test] = model.predict(facts[test])
        if facts_preds is not None:
            model = DecisionTreeClassifier(random_state=0).fit(facts_preds[train], y[train])
            preds["facts_predicates"][test] = model.predict(facts_preds[test])
        if len(set(y[train])) > 1:
            model = make_pipeline(TfidfVectorizer(token_pattern=r"(?u)\b\w[\w.]*\b", ngram_range=(1, 2), min_df=1),
                                  LogisticRegression(max_iter=2000))
            preds["description_tfidf"][test] = model.fit(text[train], y[train]).predict(text[test])
        else:
            preds["description_tfidf"][test] = y[train][0]
    out: dict = {"records": len(rows), "episodes": len(set(groups)), "folds": folds}
    for name, p in preds.items():
        if name == "facts" and facts is None:
            out[name] = {"skipped": "records carry no extras.facts_vector (D from a VLM or an imported bank)"}
            continue
        if name == "facts_predicates" and facts_preds is None:
            out[name] = {"skipped": "records carry no extras.rule_predicates"}
            continue
        out[name] = {"accuracy": round(float(np.mean(p == y)), 4), "recall": _recalls(list(y), list(p))}
    return out


_LANE_CHANGES = ("LCL", "LCR")
_ROUTE_CHANGES = ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT")


def lane_change_from_command(exps: Sequence[Experience], max_folds: int = 5) -> dict:
    """Can the navigation command alone tell a lane change (S in LCL / LCR) from the rest, on held-out episodes?

    ``all``: every record; ``discretionary``: the records whose command asks for no lane change (every
    lane change there is the driver's own choice, e.g. the plain highway scenario). Each gives the lane-change
    share and the held-out **balanced accuracy** (mean over folds) of a class-balanced decision tree on the command
    one-hot predicting "lane change": chance is 0.5 whatever the share (a constant command scores exactly 0.5).
    Above chance on ``discretionary`` means the command carries the answer."""
    rows = [e for e in exps if e.decision is not None and e.source_ref is not None and e.origin != "reflection"]
    cmd_of = {e.id: next((c for k, c in enumerate(NAV_COMMANDS) if len(e.ego_state) > k and e.ego_state[k] > 0.5),
                         None) for e in rows}
    out = {"chance_balanced_accuracy": 0.5}
    for name, sel in (("all", rows), ("discretionary", [e for e in rows if cmd_of[e.id] not in _ROUTE_CHANGES])):
        out[name] = _command_lane_change(sel, max_folds)
    return out


def _command_lane_change(rows: Sequence[Experience], max_folds: int) -> dict:
    y = [e.decision in _LANE_CHANGES for e in rows]
    groups = [f"{e.source_ref.source}/{e.source_ref.episode_id}" for e in rows]
    n_lc = sum(y)
    res: dict = {"records": len(rows), "lane_changes": n_lc, "lane_change_share": round(n_lc / max(len(rows), 1), 4)}
    folds = min(max_folds, len(set(groups)))
    if folds < 2 or n_lc == 0 or n_lc == len(rows):
        return {**res, "skipped": "needs >= 2 episodes and both lane changes and other decisions"}
    from sklearn.model_selection import GroupKFold
    from sklearn.tree import DecisionTreeClassifier

    x = np.array([[float(e.ego_state[k]) if len(e.ego_state) > k else 0.0 for k in range(len(NAV_COMMANDS))]
                  for e in rows])
    yy = np.array(y)
    scores = []  # balanced accuracy per held-out fold (folds whose test episodes hold both classes)
    for train, test in GroupKFold(n_splits=folds).split(x, yy, groups):
        if len(set(yy[test])) < 2:
            continue
        if len(set(yy[train])) < 2:
            pred = np.full(len(test), yy[train][0])
        else:
            pred = DecisionTreeClassifier(random_state=0, class_weight="balanced").fit(x[train], yy[train]).predict(
                x[test])
        t = yy[test]
        scores.append((np.mean(pred[t]) + np.mean(~pred[~t])) / 2)
    if not scores:
        return {**res, "skipped": "no held-out fold holds both lane changes and other decisions"}
    return {**res, "balanced_accuracy": round(float(np.mean(scores)), 4), "folds_scored": len(scores)}


def teacher_expert_agreement(exps: Sequence[Experience]) -> dict:
    pairs = [(e.expert_action, e.decision) for e in exps if e.expert_action is not None and e.decision is not None
             and e.origin != "reflection"]
    if not pairs:
        return {"records": 0}
    conf: dict[str, Counter] = {}
    for ex, te in pairs:
        conf.setdefault(ex, Counter())[te] += 1
    per = {ex: round(c[ex] / sum(c.values()), 4) for ex, c in sorted(conf.items())}
    return {"records": len(pairs), "agreement": round(sum(a == b for a, b in pairs) / len(pairs), 4),
            "per_expert_class": per, "confusion": {ex: dict(sorted(c.items())) for ex, c in sorted(conf.items())}}


# ------------------------------------------------------------------------------------ checks that can fail

def _warnings(q: dict) -> list[str]:
    out = []
    if not q["decisions_follow_d"]["ok"]:
        out.append(f"only {q['decisions_follow_d']['follows']:.1%} of decisions follow the rule table from D's text")
    if not q["lane_change_reversals"]["ok"]:
        out.append(f"{q['lane_change_reversals']['decision']['reversals']} lane changes are reversed at the next frame")
    ex = q["executed_vs_decided"]
    if not ex["ok"]:
        low = {a: s for a, s in ex["per_decided_action"].items() if s < ex["min_agreement"]}
        out.append(f"decided actions executed less than {ex['min_agreement']:.0%} of the time: {low}")
    tc = q["train_classes"]
    sft = tc.get("sft")  # the SFT training rows after sampling, when built
    for a in dict.fromkeys([*(tc["below_min"] if not tc["ok"] else []), *(sft["below_min"] if sft else [])]):
        after = f"; {sft['shares'][a]:.1%} of the SFT training rows after sampling" if sft else ""
        out.append(f"{a} is {tc['shares'][a]:.1%} of the training split (< {MIN_TRAIN_SHARE:.0%}){after}")
    if not q["view_coverage"]["ok"]:
        out.append(f"only {q['view_coverage']['drawn']:.1%} of the objects D names are drawn in the image")
    rv = q["reflection_verified"]
    if not rv["ok"]:
        out.append(f"{rv['corrections'] - rv['verified']} of {rv['corrections']} corrected memories are not "
                   "verified by replay")
    return out


def reflection_verified(exps: Sequence[Experience], verification: dict | None = None) -> dict:
    """Corrected memories proven by counterfactual replay (``extras.verified``, written by the reflection of
    ``agent.reflection``): ``ok`` only when every correction in the bank is; ``verification`` is the builder's
    count of what the replay decided (verified, dropped, unavoidable, ...)."""
    corrected = [e for e in exps if e.origin == "reflection"]
    verified = sum(1 for e in corrected if e.extras.get("verified") is True)
    return {"corrections": len(corrected), "verified": verified, "ok": verified == len(corrected),
            "verification": verification or {}}


def add_sft_classes(quality: dict, sft_classes: dict | None) -> None:
    """Put the SFT training rows' class histogram after sampling (``fewshot``'s ``train_classes``) into
    ``quality["train_classes"]["sft"]`` and redo the warnings."""
    if sft_classes is None:
        return
    after = sft_classes["after"]
    quality["train_classes"]["sft"] = {**after, "min_share": sft_classes["min_share"],
                                       "repeats": sft_classes["repeats"]}
    quality["warnings"] = _warnings(quality)


def memory_quality(exps: Sequence[Experience], classifiers: bool = True, reflection: dict | None = None) -> dict:
    """The ``stats.json["quality"]`` section of a bank (module docstring); ``reflection``: the builder's
    reflection stats (their replay verification counts)."""
    with_s = [e for e in exps if e.decision is not None]
    n = max(len(with_s), 1)
    bad_end = [e.id for e in with_s if not ends_in_decision(e.reasoning, e.decision)]
    # R may cite the scene description and the ego line (the prompt states both; the quoted checklist cites the
    # ego line's margin to the speed limit)
    absent = [(e.id, m) for e in with_s if (m := unsupported_mentions(e.reasoning, f"{e.description} {e.ego_text}"))]
    counts = Counter(e.decision for e in with_s)
    out = {
        "records": len(with_s),
        "r_ends_in_s": round(1 - len(bad_end) / n, 4), "r_ends_in_s_failures": bad_end[:5],
        "r_cites_absent": round(len(absent) / n, 4),
        "r_cites_absent_examples": [{"id": i, "missing": m[:5]} for i, m in absent[:5]],
        "decisions": {a: counts.get(a, 0) for a in META_ACTIONS},
        "decision_shares": {a: round(counts.get(a, 0) / n, 4) for a in META_ACTIONS},
        "rules": dict(sorted(Counter(e.teacher.get("rule_id") for e in with_s if e.teacher.get("rule_id")).items())),
        "teacher_expert": teacher_expert_agreement(exps),
        "decisions_follow_d": decisions_follow_d(exps), "lane_change_reversals": lane_change_reversals(exps),
        "executed_vs_decided": executed_vs_decided(exps), "train_classes": train_classes(exps),
        "view_coverage": view_coverage(exps),
        "reflection_verified": reflection_verified(exps, (reflection or {}).get("verification")),
    }
    out["warnings"] = _warnings(out)
    if classifiers:
        out["heldout"] = heldout_accuracy(exps)
        out["lane_change_from_command"] = lane_change_from_command(exps)
    return out


def fewshot_agreement(queries: Sequence[Experience], exemplars: Sequence[Sequence[Experience]]) -> dict:
    """How often the retrieved exemplars share the query's decision: the mean share per query and the share of
    queries whose exemplars' majority decision is the query's, overall and per query class, per split."""
    out: dict = {}
    by_split: dict[str, list[tuple[str, list[str]]]] = {}
    for q, ex in zip(queries, exemplars, strict=True):
        if ex:
            by_split.setdefault(q.split, []).append((q.decision, [e.decision for e in ex]))
    for split, items in sorted(by_split.items()):
        def summary(sel):
            share = sum(sum(d == s for d in ds) / len(ds) for s, ds in sel) / len(sel)
            major = sum(Counter(ds).most_common(1)[0][0] == s for s, ds in sel) / len(sel)
            return {"queries": len(sel), "exemplar_share": round(share, 4), "majority_match": round(major, 4)}
        out[split] = {"all": summary(items),
                      "per_class": {c: summary([it for it in items if it[0] == c])
                                    for c in META_ACTIONS if any(it[0] == c for it in items)}}
    return out
