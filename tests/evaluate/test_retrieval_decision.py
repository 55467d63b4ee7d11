"""What ``eval retrieval`` says about the memory's use of a retrieval: the exemplars' decisions (on hand-made
rankings and on a tiny set with a decision column) and the score spread; older sets skip decisions with a reason."""

from __future__ import annotations

import json

import numpy as np
import pytest

from workbench.cli import main
from workbench.evaluate import metrics as M
from workbench.testing.tiny_contrastive import make_tiny_contrastive, make_tiny_decision_set, tiny_recipe
from workbench.train.harness import train


def test_decision_metrics_on_a_hand_made_ranking():
    q = np.array([0, 1, 2, -1, 4])  # the last-but-one query has no decision: left out
    b = np.array([0, 0, 1, 2, 2, -1, 4])
    top = np.array([[0, 1, 2],    # 0: agree 2/3, top-1 right, vote 0 right
                    [3, 2, 4],    # 1: agree 1/3, top-1 wrong, vote 2 (two of three) wrong
                    [2, 3, 0],    # 2: agree 1/3, top-1 wrong, tie 1/2/0 -> best-ranked 1, wrong
                    [0, 0, 0],
                    [6, 5, -1]])  # 4: agree 1/3 (unknown and missing rows never agree), top-1 right, vote 4
    m = M.decision_metrics(top, q, b)
    assert m["n_queries"] == 4
    assert m["p_at_1"] == pytest.approx(2 / 4)
    assert m["exemplar_agreement_k3"] == pytest.approx((2 + 1 + 1 + 1) / 12)
    assert m["vote_accuracy_k3"] == pytest.approx(2 / 4)
    assert m["p_at_1_balanced"] == pytest.approx((1 + 0 + 0 + 1) / 4)  # one query per class here


def test_vote_ties_go_to_the_best_ranked_and_unknowns_never_win():
    codes = np.array([[1, 2, 2], [3, 1, 2], [-1, -2, 5], [-1, -1, -2], [4, -1, 4]])
    assert M.majority_vote(codes).tolist() == [2, 3, 5, -1, 4]


def test_constant_answer_and_score_spread():
    q, b = np.array([4, 4, 4, 0, 1, -1]), np.array([0, 4, 1])
    c = M.constant_decision_metrics(q, b)
    assert c["p_at_1"] == c["exemplar_agreement_k3"] == pytest.approx(3 / 5) and c["p_at_1_balanced"] == pytest.approx(1 / 3)
    allowed = np.ones((2, 5), bool)
    flat = M.score_spread(np.full((2, 5), 0.7), allowed)
    assert flat["spread"] == pytest.approx(0.0) and flat["flagged"]
    sims = np.array([[1.0, 0.9, 0.8, 0.0, -0.5], [0.5, 0.5, 0.5, 0.5, 0.5]])
    allowed[0, 0] = False  # never the query's own episode: the best allowed are 0.9, 0.8, 0.0
    s = M.score_spread(sims, allowed)
    assert s["top_k_mean"] == pytest.approx(((0.9 + 0.8 + 0.0) / 3 + 0.5) / 2)
    assert s["median"] == pytest.approx((0.4 + 0.5) / 2) and not s["flagged"]


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("evdec")
    data = make_tiny_decision_set(tmp / "con", {"train": 4, "val": 2})
    train(tiny_recipe(tmp, data, "enc", model__decision_dim=16, optim__epochs=3))
    out = tmp / "out"
    assert main(["eval", "retrieval", "--bank", f"{data}:train", "--queries", f"{data}:val", "--encoder",
                 str(tmp / "enc"), "--out", str(out), "tsne=false", "baselines=[random,ego,ego_prev,untrained]"]) == 0
    return json.loads((out / "results.json").read_text()), out


def test_every_method_gets_decision_metrics_and_a_score_spread(evaluated):
    r, out = evaluated
    assert {"random", "ego", "ego_prev", "untrained", "enc"} <= set(r["methods"]) and "decision_skipped" not in r
    for name, m in r["methods"].items():
        d, s = m["decision"], m["score_spread"]
        assert set(d) == {"p_at_1", "p_at_1_balanced", "exemplar_agreement_k3", "vote_accuracy_k3", "n_queries"}
        assert d["n_queries"] == 22  # 24 queries; frame 6 of each 12-frame episode has no decision
        assert all(0.0 <= d[k] <= 1.0 for k in d if k != "n_queries"), name
        assert s["spread"] == pytest.approx(s["top_k_mean"] - s["median"]) and s["flagged"] == (s["spread"] < 0.01)
    assert r["constant"]["decision"]["p_at_1"] >= 0.25
    # the heads of a 3-head token: ACT / ACC P@1 on g_act / g_acc (32 each), decisions on all 80 values
    assert r["methods"]["enc"]["act"]["p_at_1"] > r["chance"]["act"]
    assert np.load(out / "tokens_enc_bank.npy").shape == (48, 80)
    report = (out / "report.md").read_text()
    assert "exemplar agreement @3" in report and "| best constant | " in report and "| enc | " in report


def test_a_set_without_decisions_still_evaluates_and_says_why_not(tmp_path):
    data = make_tiny_contrastive(tmp_path / "old", {"train": 3, "val": 1})
    out = tmp_path / "out"
    assert main(["eval", "retrieval", "--bank", f"{data}:train", "--queries", f"{data}:val", "--out", str(out),
                 "tsne=false", "baselines=[random,ego]"]) == 0
    r = json.loads((out / "results.json").read_text())
    assert "no decision column" in r["decision_skipped"]
    assert all("decision" not in m and "score_spread" in m for m in r["methods"].values())
    assert "Decisions skipped" in (out / "report.md").read_text()
