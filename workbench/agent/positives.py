"""The positive rules of the contrastive ACT / ACC spaces, in one place.

The scene encoder's two contrastive spaces (LeapVAD, following the paper):

* **ACT** (action / steering): two frames are positives when their normalised steering values differ by
  less than ``sigma``: ``|steer_a - steer_b| < sigma`` (``SIGMA_ACT`` = 0.04 by default; steer in [-1, 1],
  positive = right). The comparison is strict: a difference of exactly ``sigma`` is a negative. Differences
  within ``BOUNDARY_EPS`` (1e-6) below ``sigma`` also count as negatives, so the boundary does not depend on
  float32/float64 rounding (``0.30 - 0.26`` is ``0.03999999999999998`` in float64).
* **ACC** (acceleration / braking): two frames are positives when both brake or both do not
  (``brake_on`` equal).
* **DEC** (decision, the encoder's optional third space): two frames are positives when the memory bank's
  decision S of both is known and the same meta-action. Decisions travel as int codes
  (:func:`decision_codes`: the index in ``META_ACTIONS``, -1 = unknown); an unknown code is neither a positive
  nor a negative of anything.

The builders (``stats.json``), the encoder's loss and the evaluation all import these functions, so the rules
cannot drift apart. Inputs may be Python sequences, numpy arrays or torch tensors (torch is only imported if
you pass tensors); outputs are of the same kind (a bool ``np.ndarray`` or a bool ``torch.Tensor``).

:func:`chance_p_at_1` is the P@1 that random retrieval scores in a space (the floor a trained encoder must
beat): the mean over queries of the share of bank entries, the query's own episode excluded, that are positive.

By default both mask functions are *pairwise*: 1-D inputs of lengths N and M give an [N, M] mask (entry i, j
compares ``a[i]`` with ``b[j]``). ``pairwise=False`` compares element-wise with broadcasting.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from workbench.logs.schema import META_ACTIONS

#: Default ACT positive threshold on |Δsteer| (normalised steering units).
SIGMA_ACT = 0.04
#: Differences closer than this to sigma count as negatives (float rounding guard).
BOUNDARY_EPS = 1e-6
#: The code of a frame whose decision is unknown (the teacher failed, or an older set without decisions).
UNKNOWN_DECISION = -1
#: The mirror image of each decision (a horizontal flip swaps the lane changes).
MIRRORED_DECISION = {"LCL": "LCR", "LCR": "LCL"}


def _is_torch(x: Any) -> bool:
    return type(x).__module__.split(".", 1)[0] == "torch"


def _as_array(x: Any, like_torch: bool, dtype: str) -> Any:
    if like_torch:
        import torch

        t = x if _is_torch(x) else torch.as_tensor(np.asarray(x))
        return t.bool() if dtype == "bool" else t.to(torch.float64)
    a = np.asarray(x.detach().cpu().numpy() if _is_torch(x) else x)
    return a.astype(bool) if dtype == "bool" else a.astype(np.float64)


def _pair(a: Any, b: Any, pairwise: bool) -> tuple[Any, Any]:
    if not pairwise:
        return a, b
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"pairwise masks need 1-D inputs, got shapes {tuple(a.shape)} and {tuple(b.shape)}")
    return a[:, None], b[None, :]


def act_positive_mask(steer_a: Any, steer_b: Any = None, sigma: float = SIGMA_ACT, *, pairwise: bool = True) -> Any:
    """ACT positives: ``|steer_a - steer_b| < sigma`` (strict; steer normalised [-1, 1]).

    ``steer_b`` defaults to ``steer_a`` (the [N, N] mask of a batch against itself; the diagonal is True,
    drop it yourself when a frame must not be its own positive). Returns a bool array/tensor.
    """
    if sigma <= 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    use_torch = _is_torch(steer_a) or _is_torch(steer_b)
    a = _as_array(steer_a, use_torch, "float")
    b = a if steer_b is None else _as_array(steer_b, use_torch, "float")
    a, b = _pair(a, b, pairwise)
    return abs(a - b) < (sigma - BOUNDARY_EPS)


def acc_positive_mask(brake_a: Any, brake_b: Any = None, *, pairwise: bool = True) -> Any:
    """ACC positives: both frames brake or both do not (``brake_on`` flags, bool or 0/1).

    ``brake_b`` defaults to ``brake_a``. Returns a bool array/tensor.
    """
    use_torch = _is_torch(brake_a) or _is_torch(brake_b)
    a = _as_array(brake_a, use_torch, "bool")
    b = a if brake_b is None else _as_array(brake_b, use_torch, "bool")
    a, b = _pair(a, b, pairwise)
    return a == b


def decision_codes(decisions: Any) -> np.ndarray:
    """int64 codes of meta-action names (index in ``META_ACTIONS``); ``None`` / unknown names -> -1."""
    index = {a: i for i, a in enumerate(META_ACTIONS)}
    return np.array([index.get(d, UNKNOWN_DECISION) if isinstance(d, str) else UNKNOWN_DECISION for d in decisions],
                    dtype=np.int64)


def mirror_decision_codes(codes: Any) -> Any:
    """Codes of the mirrored frames: LCL <-> LCR, the rest unchanged (numpy array or torch tensor)."""
    lcl, lcr = META_ACTIONS.index("LCL"), META_ACTIONS.index("LCR")
    if _is_torch(codes):
        out = codes.clone()
    else:
        out = np.array(codes, copy=True)
    out[codes == lcl] = lcr
    out[codes == lcr] = lcl
    return out


def dec_positive_mask(code_a: Any, code_b: Any = None, *, pairwise: bool = True) -> tuple[Any, Any]:
    """(positives, negatives) of the DEC space: both codes known and equal / both known and different.

    ``code_b`` defaults to ``code_a``. An unknown code (< 0) is in neither mask, so a query or key without a
    decision adds nothing to a loss or a metric.
    """
    use_torch = _is_torch(code_a) or _is_torch(code_b)
    if use_torch:
        import torch

        a = code_a if _is_torch(code_a) else torch.as_tensor(np.asarray(code_a))
        b = a if code_b is None else (code_b if _is_torch(code_b) else torch.as_tensor(np.asarray(code_b)))
    else:
        a = np.asarray(code_a)
        b = a if code_b is None else np.asarray(code_b)
    a, b = _pair(a, b, pairwise)
    known = (a >= 0) & (b >= 0)
    return known & (a == b), known & (a != b)


def positive_fraction(mask: Any, exclude_self: bool = True) -> float:
    """Mean fraction of positives per query (row) of a square [N, N] mask, the diagonal excluded by default."""
    m = np.asarray(mask.detach().cpu().numpy() if _is_torch(mask) else mask, dtype=bool)
    n = m.shape[0]
    if n == 0:
        return 0.0
    if exclude_self:
        if m.shape[0] != m.shape[1] or n < 2:
            return 0.0
        return float((m.sum(axis=1) - np.diag(m)).mean() / (n - 1))
    return float(m.mean())


def _within_counts(query: np.ndarray, bank_sorted: np.ndarray, thr: float) -> np.ndarray:
    """Per query, how many bank values ``b`` satisfy ``|q - b| < thr`` (``bank_sorted`` ascending)."""
    return (np.searchsorted(bank_sorted, query + thr, side="left")
            - np.searchsorted(bank_sorted, query - thr, side="right"))


def chance_p_at_1(query_values: Any, query_groups: Any, bank_values: Any = None, bank_groups: Any = None, *,
                  space: str = "act", sigma: float = SIGMA_ACT) -> float | None:
    """Expected P@1 of random retrieval: the mean over queries of the share of bank entries that are positives
    of the query, the entries of the query's own group (its episode) left out of the bank.

    ``space="act"``: values are normalised steer, positive when ``|Δsteer| < sigma`` (the rule of
    :func:`act_positive_mask`); ``space="acc"``: values are ``brake_on`` flags, positive when equal.
    ``bank_*`` default to the queries (one split against itself). ``*_groups`` are episode keys (any
    hashable values, e.g. ``"dataset/episode"``). Sorting and ``searchsorted`` make it O((N + M) log M), so
    it runs on every query of a large set. Returns None when no query has a bank entry outside its group
    (e.g. a split of one episode); such queries are left out of the mean otherwise.
    """
    if space not in ("act", "acc"):
        raise ValueError(f"space must be 'act' or 'acc', got {space!r}")
    if space == "act" and sigma <= 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    kind = "float" if space == "act" else "bool"
    q = _as_array(query_values, False, kind).astype(np.float64).ravel()
    b = q if bank_values is None else _as_array(bank_values, False, kind).astype(np.float64).ravel()
    qg = np.asarray(query_groups).ravel()
    bg = qg if bank_groups is None else np.asarray(bank_groups).ravel()
    if len(qg) != len(q) or len(bg) != len(b):
        raise ValueError(f"values and groups differ in length: {len(q)}/{len(qg)} queries, {len(b)}/{len(bg)} bank")
    if not len(q) or not len(b):
        return None
    # Booleans as 0/1 with a threshold of 0.5: "equal" is "closer than 0.5".
    thr = sigma - BOUNDARY_EPS if space == "act" else 0.5
    positives = _within_counts(q, np.sort(b), thr).astype(np.float64)
    bank_size = np.full(len(q), float(len(b)))
    codes = np.unique(np.concatenate([qg, bg]), return_inverse=True)[1]
    q_codes, b_codes = codes[:len(qg)], codes[len(qg):]
    b_order, q_order = np.argsort(b_codes, kind="stable"), np.argsort(q_codes, kind="stable")
    b_codes_sorted, q_codes_sorted = b_codes[b_order], q_codes[q_order]
    for code in np.unique(q_codes):
        lo, hi = np.searchsorted(b_codes_sorted, [code, code + 1])
        if lo == hi:
            continue  # no bank entry of this group
        own = np.sort(b[b_order[lo:hi]])
        qlo, qhi = np.searchsorted(q_codes_sorted, [code, code + 1])
        idx = q_order[qlo:qhi]
        positives[idx] -= _within_counts(q[idx], own, thr)
        bank_size[idx] -= hi - lo
    keep = bank_size > 0
    if not keep.any():
        return None
    return float(np.mean(positives[keep] / bank_size[keep]))


def steer_bin(steer: Any, bins: int) -> np.ndarray:
    """Equal-width bin index in [0, bins) of normalised steer values (clipped to [-1, 1])."""
    s = np.clip(_as_array(steer, False, "float"), -1.0, 1.0)
    return np.minimum(((s + 1.0) / 2.0 * bins).astype(int), bins - 1)
