"""Retrieval metrics of the two contrastive spaces: P@k, chance level, steer-bin-balanced P@1, PR + AP.

A retrieved bank entry is *relevant* to a query by the positive rules of
:mod:`workbench.agent.positives` (ACT: |Δsteer| < σ; ACC: same brake state). Bank entries of the query's
own episode are never retrieved and never counted (``allowed``), in the chance level too.
"""

from __future__ import annotations

import numpy as np

from workbench.agent.positives import acc_positive_mask, act_positive_mask
from workbench.builders.contrastive import steer_bin
from workbench.evaluate.search import normalise


def relevance(space: str, q_steer, q_brake, b_steer, b_brake, sigma: float) -> np.ndarray:
    """bool [Q, N]: bank entry j is a positive for query i in ``space`` (act | acc)."""
    if space == "act":
        return act_positive_mask(np.asarray(q_steer), np.asarray(b_steer), sigma)
    return acc_positive_mask(np.asarray(q_brake), np.asarray(b_brake))


def precision_at_k(top_idx: np.ndarray, rel: np.ndarray, ks: list[int]) -> tuple[dict[str, float], np.ndarray]:
    """({"k": mean P@k}, per-query P@1). ``top_idx`` [Q, max k] (-1 = nothing allowed; counts as a miss)."""
    hits = np.where(top_idx >= 0, np.take_along_axis(rel, np.maximum(top_idx, 0), axis=1), False)
    return ({str(k): float(hits[:, :k].mean()) if len(hits) else 0.0 for k in ks},
            hits[:, 0].astype(np.float64))


def chance_level(rel: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Per-query expected P@1 of a uniformly random allowed bank entry."""
    n_allowed = allowed.sum(1)
    return np.where(n_allowed > 0, (rel & allowed).sum(1) / np.maximum(n_allowed, 1), 0.0)


def best_constant_level(rel: np.ndarray, allowed: np.ndarray, q_steer: np.ndarray | None = None,
                        bins: int = 20) -> float:
    """P@1 of the best *constant* answer: one bank entry returned for every query (chosen with the query labels,
    so an upper bound on any constant answer). On imbalanced labels it is far above chance: always retrieving a
    frame that does not brake scores the share of non-braking queries. With ``q_steer``: the steer-bin-balanced
    version (per-bin hit rate averaged over bins, then the best entry)."""
    if not rel.size:
        return 0.0
    hit = (rel & allowed).astype(np.float64)
    if q_steer is None:
        return float(hit.mean(0).max())
    b = steer_bin(q_steer, bins)
    return float(np.mean([hit[b == i].mean(0) for i in np.unique(b)], axis=0).max())


def balanced_mean(per_query: np.ndarray, q_steer: np.ndarray, bins: int) -> float:
    """Mean over (non-empty) steer bins of the per-bin mean: every steering regime counts the same."""
    b = steer_bin(q_steer, bins)
    means = [per_query[b == i].mean() for i in np.unique(b)]
    return float(np.mean(means)) if means else 0.0


def sample_pairs(allowed: np.ndarray, max_pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(query rows, bank rows) of allowed pairs, a deterministic subsample when more than ``max_pairs``."""
    qi, bj = np.nonzero(allowed)
    if len(qi) > max_pairs:
        keep = np.sort(np.random.default_rng(seed).choice(len(qi), max_pairs, replace=False))
        qi, bj = qi[keep], bj[keep]
    return qi, bj


def pr_and_ap(scores: np.ndarray, labels: np.ndarray, max_points: int = 400) -> tuple[float, dict]:
    """Average precision and a thinned PR curve ({"precision": [...], "recall": [...]}) of scored pairs."""
    from sklearn.metrics import average_precision_score, precision_recall_curve

    if labels.all() or not labels.any():
        return float(labels.mean()) if len(labels) else 0.0, {"precision": [], "recall": []}
    ap = float(average_precision_score(labels, scores))
    p, r, _ = precision_recall_curve(labels, scores)
    step = max(1, len(p) // max_points)
    return ap, {"precision": p[::step].round(5).tolist(), "recall": r[::step].round(5).tolist()}


def normalise_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return normalise(a), normalise(b)


# ---- the memory's use of a retrieval: the decisions of the retrieved exemplars ----------------------------
#: Exemplars a query gets (the fast system's k).
DECISION_K = 3
#: A retrieval whose top-k similarity exceeds the median by less than this ranks almost at random.
SPREAD_FLAG = 0.01


def majority_vote(codes: np.ndarray) -> np.ndarray:
    """Per row of decision codes [Q, k] (best first; < 0 = no decision), the most frequent known code, ties to
    the best-ranked of the tied; -1 for a row with none."""
    known = codes >= 0
    counts = np.where(known, (codes[:, :, None] == codes[:, None, :]).sum(2), -1)
    pick = counts.argmax(1)  # argmax takes the first (best-ranked) of equal counts
    won = np.take_along_axis(codes, pick[:, None], 1)[:, 0]
    return np.where(known.any(1), won, -1)


def decision_metrics(top_idx: np.ndarray, q_decision: np.ndarray, b_decision: np.ndarray,
                     k: int = DECISION_K) -> dict:
    """How often the retrieved exemplars carry the query's decision, over queries with a known decision.

    ``top_idx`` [Q, >= k] bank rows best first (-1: none); ``*_decision`` int codes (-1: unknown; an unknown or
    missing exemplar never agrees). ``p_at_1``: the top-1's decision is the query's; ``p_at_1_balanced``: its
    mean over the query decisions; ``exemplar_agreement_k3``: the share of the top-k with the query's decision;
    ``vote_accuracy_k3``: the top-k's :func:`majority_vote` is the query's decision."""
    known = q_decision >= 0
    qd, top = q_decision[known], top_idx[known, :k]
    got = np.where(top >= 0, b_decision[np.maximum(top, 0)], -2)
    agree = got == qd[:, None]
    if not len(qd):
        return {"p_at_1": 0.0, "p_at_1_balanced": 0.0, "exemplar_agreement_k3": 0.0, "vote_accuracy_k3": 0.0,
                "n_queries": 0}
    p1 = agree[:, 0]
    return {"p_at_1": float(p1.mean()),
            "p_at_1_balanced": float(np.mean([p1[qd == c].mean() for c in np.unique(qd)])),
            "exemplar_agreement_k3": float(agree.mean()),
            "vote_accuracy_k3": float((majority_vote(got) == qd).mean()),
            "n_queries": int(len(qd))}


def constant_decision_metrics(q_decision: np.ndarray, b_decision: np.ndarray) -> dict:
    """:func:`decision_metrics` of the best constant answer (one bank entry for every query, chosen with the
    query labels: the most frequent query decision the bank holds): the bar of imbalanced decisions."""
    qd = q_decision[q_decision >= 0]
    have = np.unique(b_decision[b_decision >= 0])
    if not len(qd) or not len(have):
        return {"p_at_1": 0.0, "p_at_1_balanced": 0.0, "exemplar_agreement_k3": 0.0, "vote_accuracy_k3": 0.0,
                "n_queries": int(len(qd))}
    share = max(float((qd == c).mean()) for c in have)
    balanced = 1.0 / len(np.unique(qd))  # one class right, the others all wrong
    return {"p_at_1": share, "p_at_1_balanced": balanced, "exemplar_agreement_k3": share, "vote_accuracy_k3": share,
            "n_queries": int(len(qd))}


def score_spread(sims: np.ndarray, allowed: np.ndarray, k: int = DECISION_K) -> dict:
    """How far the top-k similarities stand above the typical bank entry, per query then averaged:
    ``top_k_mean`` (mean of the k best allowed similarities), ``median`` (of all allowed ones), ``spread`` (their
    difference) and ``flagged`` (spread < ``SPREAD_FLAG``: the ranking barely tells the exemplars from the
    rest, as a near-constant vector does)."""
    s = np.where(allowed, sims, np.nan).astype(np.float64)
    rows = allowed.sum(1) > 0
    if not rows.any():
        return {"top_k_mean": 0.0, "median": 0.0, "spread": 0.0, "flagged": True, "k": k}
    s = s[rows]
    kk = min(k, s.shape[1])
    best = -np.sort(-np.nan_to_num(s, nan=-np.inf), axis=1)[:, :kk]
    counts = np.minimum(allowed[rows].sum(1), kk)
    top_mean = np.array([b[:c].mean() for b, c in zip(best, counts, strict=True)])
    med = np.nanmedian(s, axis=1)
    top, mid = float(top_mean.mean()), float(med.mean())
    return {"top_k_mean": top, "median": mid, "spread": top - mid, "flagged": bool(top - mid < SPREAD_FLAG), "k": k}
