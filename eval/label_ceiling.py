"""How predictable is the ACC label (brake_on) from what a single-frame scene encoder could see?

A retrieval whose top-1 shares the query's brake state with probability p has ACC P@1 = p, and the best
classifier of the label from the same inputs bounds p. This script trains one gradient-boosted classifier per
input group on the contrastive set's training episodes and scores it on the held-out ones, with the ground-truth
scene facts of the memory bank built from the same logs (``workbench build memory``) standing in for a perfect
perception of each group:

* ego state (the encoder's 9 values), + the geometry one top-down frame shows (lead / obstacle / lane gaps),
  + the speed limit (not in the image or the ego state), + closing speeds (need two frames), all facts.

    python eval/label_ceiling.py --contrastive data/contrastive --bank data/memory --out eval_out/ceiling

Besides each classifier's accuracy, ``retrieval_p_at_1`` is the ACC P@1 of a *perfect* encoder of those inputs
(its nearest neighbour has the same inputs, so its label agrees with probability p² + (1 - p)², p = P(brake |
inputs) as the classifier estimates it). Writes ``results.json`` (``{"n_train", "n_val", "majority", "groups":
{NAME: {"accuracy", "retrieval_p_at_1"}}}``) and ``report.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

GEOMETRY = ["lead", "lead_gap_m", "obstacle", "obstacle_gap_m", "left_exists", "right_exists", "left_ahead_gap_m",
            "right_ahead_gap_m", "light_red", "lead_stopped"]
GROUPS = {
    "ego state (9 values)": [],
    "+ one-frame geometry": GEOMETRY,
    "+ speed limit": GEOMETRY + ["limit_known", "over_limit_mps"],
    "+ closing speeds (two frames)": GEOMETRY + ["lead_closing_mps", "lead_time_gap_s", "lead_ttc_s", "lead_speed_mps",
                                                 "left_free", "right_free"],
    "all scene facts": None,
}


def label_ceiling(contrastive: Path, bank: Path) -> dict:
    import pandas as pd
    from sklearn.ensemble import HistGradientBoostingClassifier

    from workbench.agent.facts_vector import FACT_FEATURES

    facts = {}
    with open(bank / "bank.jsonl", encoding="utf-8") as f:
        for line in f:
            r = json.loads(line)
            if r.get("extras", {}).get("facts_vector") is not None:
                facts[r["id"]] = r["extras"]["facts_vector"]
    splits = {s: pd.read_parquet(contrastive / f"{s}.parquet") for s in ("train", "val")}
    for s, d in splits.items():
        missing = int((~d.id.isin(facts)).sum())
        if missing == len(d):
            raise SystemExit(f"{bank}/bank.jsonl: none of {contrastive}/{s}.parquet's ids has facts (same logs?)")
        splits[s] = d[d.id.isin(facts)]
    names = list(FACT_FEATURES)

    def features(d, cols):
        fv = np.array([facts[i] for i in d.id])
        cols = names if cols is None else cols
        return np.hstack([np.stack(d.ego_state.values)] + [fv[:, [names.index(c)]] for c in cols])

    y_train, y_val = splits["train"].brake_on.values, splits["val"].brake_on.values
    out = {"n_train": len(y_train), "n_val": len(y_val), "majority": float(max(y_val.mean(), 1 - y_val.mean())),
           "groups": {}}
    for name, cols in GROUPS.items():
        clf = HistGradientBoostingClassifier(random_state=0).fit(features(splits["train"], cols), y_train)
        x_val = features(splits["val"], cols)
        p = clf.predict_proba(x_val)[:, 1]
        # a perfect encoder of these inputs retrieves a frame with the same inputs, whose label is drawn from
        # the same P(brake | inputs) = p: its ACC P@1 is p^2 + (1 - p)^2, below the classifier's max(p, 1 - p)
        out["groups"][name] = {"accuracy": round(float(clf.score(x_val, y_val)), 4),
                               "retrieval_p_at_1": round(float(np.mean(p * p + (1 - p) * (1 - p))), 4)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--contrastive", type=Path, required=True, help="a built contrastive set (train/val parquet)")
    ap.add_argument("--bank", type=Path, required=True, help="a memory bank built from the same logs")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    from workbench.fileio import write_json_atomic, write_text_atomic

    res = label_ceiling(a.contrastive, a.bank)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = "\n".join(f"| {k} | {v['accuracy']:.3f} | {v['retrieval_p_at_1']:.3f} |" for k, v in res["groups"].items())
    write_json_atomic(a.out / "results.json", res)
    write_text_atomic(
        a.out / "report.md",
        f"# brake_on from single-frame inputs (held-out episodes)\n\n{res['n_train']} training / {res['n_val']} "
        f"held-out frames; always answering the majority state: {res['majority']:.3f}. Retrieval P@1: "
        "that of a perfect encoder of the inputs (p² + (1 - p)², p = the classifier's P(brake | inputs)).\n\n"
        f"| inputs | classifier accuracy | retrieval P@1 |\n|---|---|---|\n{rows}\n")
    print((a.out / "report.md").read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
