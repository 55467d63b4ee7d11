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
