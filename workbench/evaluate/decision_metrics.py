"""Decision metrics of the fast system: accuracy over the 6 meta-actions, per-class precision/recall/support,
the confusion matrix (with an ``INVALID`` column for unparseable answers), parse-failure rate, majority rate.

An answer that does not parse with the shared parser (``workbench.agent.prompts.parse_answer``: missing
or out-of-vocabulary decision, ambiguous or conflicting decisions) counts as a parse failure *and* as wrong.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import numpy as np

from workbench.agent.prompts import parse_answer
from workbench.agent.vocabulary import META_ACTIONS

INVALID = "INVALID"


def decision_of(answer: str | None) -> str | None:
    return parse_answer(answer or "").decision


def score(targets: list[str], predictions: list[str | None]) -> dict:
    """Metrics of predicted decisions (None = parse failure) against target decisions."""
    n = len(targets)
    if n == 0:
        return {"n": 0, "accuracy": 0.0, "majority_class_rate": 0.0, "majority_class": None,
                "parse_failure_rate": 0.0, "per_class": {}, "confusion": {"labels": [], "matrix": []}}
    correct = sum(p == t for p, t in zip(predictions, targets, strict=True))
    counts = Counter(targets)
    majority, m = counts.most_common(1)[0]
    per_class = {}
    for a in META_ACTIONS:
        tp = sum(p == a and t == a for p, t in zip(predictions, targets, strict=True))
        pred_a = sum(p == a for p in predictions)
        per_class[a] = {"precision": tp / pred_a if pred_a else 0.0, "recall": tp / counts[a] if counts[a] else 0.0,
                        "support": counts[a], "predicted": pred_a}
    cols = [*META_ACTIONS, INVALID]
    mat = np.zeros((len(META_ACTIONS), len(cols)), dtype=int)
    for p, t in zip(predictions, targets, strict=True):
        mat[META_ACTIONS.index(t), cols.index(p if p is not None else INVALID)] += 1
    return {"n": n, "accuracy": correct / n, "majority_class_rate": m / n, "majority_class": majority,
            "parse_failure_rate": sum(p is None for p in predictions) / n, "per_class": per_class,
            "confusion": {"rows": list(META_ACTIONS), "cols": cols, "matrix": mat.tolist()}}


def plot_confusion(confusion: dict, path: str | os.PathLike, title: str) -> Path:
    """Counts per (target row, predicted column) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mat = np.asarray(confusion["matrix"])
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    ax.imshow(mat, cmap="Blues")
    ax.set_xticks(range(len(confusion["cols"])), confusion["cols"])
    ax.set_yticks(range(len(confusion["rows"])), confusion["rows"])
    ax.set_xlabel("predicted")
    ax.set_ylabel("target")
    ax.set_title(title)
    for i in range(mat.shape[0]):
        for j in range(mat.shape[1]):
            if mat[i, j]:
                ax.text(j, i, str(mat[i, j]), ha="center", va="center",
                        color="white" if mat[i, j] > mat.max() / 2 else "black")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
