"""eval/label_ceiling.py on a made-up set whose brake label is one scene fact (the speed-limit excess)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from workbench.agent.facts_vector import FACT_FEATURES

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("label_ceiling", ROOT / "eval" / "label_ceiling.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_label_the_inputs_do_not_show_stays_near_chance(tmp_path):
    rng = np.random.default_rng(0)
    con, bank = tmp_path / "con", tmp_path / "mem"
    con.mkdir(), bank.mkdir()
    rows = []
    for split, n in (("train", 600), ("val", 300)):
        over = rng.uniform(-5, 5, n)  # m/s over the limit: brakes when > 1, which the ego state does not show
        ids = [f"{split}/{i}" for i in range(n)]
        pd.DataFrame({"id": ids, "ego_state": [[0, 0, 0, 1, 0, 0, 20.0, 0.0, 20.0]] * n,
                      "brake_on": over > 1.0}).to_parquet(con / f"{split}.parquet")
        for i, o in zip(ids, over, strict=True):
            fv = [0.0] * len(FACT_FEATURES)
            fv[FACT_FEATURES.index("over_limit_mps")] = float(o)
            rows.append({"id": i, "extras": {"facts_vector": fv}})
    (bank / "bank.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "out"
    assert _script().main(["--contrastive", str(con), "--bank", str(bank), "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    g = res["groups"]
    assert res["n_val"] == 300 and res["majority"] == pytest.approx(max(res["majority"], 1 - res["majority"]))
    assert g["ego state (9 values)"]["accuracy"] == pytest.approx(res["majority"], abs=0.02)
    assert g["+ speed limit"]["accuracy"] > 0.97 and g["all scene facts"]["accuracy"] > 0.97
    assert g["+ one-frame geometry"]["accuracy"] < 0.8
    # a perfect encoder of uninformative inputs retrieves at p^2 + (1 - p)^2, below the majority share
    assert g["ego state (9 values)"]["retrieval_p_at_1"] < res["majority"]
    assert "| + speed limit |" in (out / "report.md").read_text()
