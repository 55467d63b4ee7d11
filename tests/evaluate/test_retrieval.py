"""``workbench eval retrieval`` on a tiny trained encoder: results.json schema, report, figures, baselines."""

import json

import pytest

from workbench.cli import main
from workbench.testing.tiny_contrastive import make_tiny_contrastive, tiny_recipe
from workbench.train.harness import train


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    data = make_tiny_contrastive(tmp / "con", {"train": 8, "val": 2})
    train(tiny_recipe(tmp, data, "enc", optim__epochs=16))
    out = tmp / "out"
    rc = main(["eval", "retrieval", "--bank", f"{data}:train", "--queries", f"{data}:val", "--encoder",
               str(tmp / "enc"), "--out", str(out), "tsne_max_points=20"])
    assert rc == 0
    return json.loads((out / "results.json").read_text()), out


def test_results_json_follows_the_schema(evaluated):
    r, _ = evaluated
    assert r["n_queries"] == 24 and r["n_bank"] == 96 and r["sigma_act"] == pytest.approx(0.04)
    assert set(r["chance"]) >= {"act", "acc"} and 0 < r["chance"]["act"] < 1
    assert r["constant"]["acc"] >= max(r["chance"]["acc"], 0.5) and r["constant"]["act"] >= r["chance"]["act"]
    assert {"random", "ego", "untrained", "enc"} <= set(r["methods"])
    for m in r["methods"].values():
        assert set(m["act"]) == {"p_at_1", "p_at_1_balanced", "p_at_k", "ap"}
        assert set(m["acc"]) == {"p_at_1", "p_at_k", "ap"}
        assert set(m["act"]["p_at_k"]) == {"1", "3", "5"} and m["act"]["p_at_k"]["1"] == m["act"]["p_at_1"]
        assert all(0.0 <= v <= 1.0 for v in (m["act"]["ap"], m["acc"]["ap"], m["acc"]["p_at_1"]))


def test_trained_encoder_beats_chance_and_the_untrained_one(evaluated):
    r, _ = evaluated
    enc, un = r["methods"]["enc"], r["methods"]["untrained"]
    assert enc["act"]["p_at_1"] > r["chance"]["act"] + 0.2
    assert enc["acc"]["p_at_1"] > r["chance"]["acc"] + 0.2
    assert enc["act"]["ap"] > un["act"]["ap"] and enc["acc"]["ap"] > un["acc"]["ap"]


def test_text_baseline_is_skipped_with_a_reason_and_figures_are_written(evaluated):
    r, out = evaluated
    assert "text" in r["skipped"] and "native" in r["skipped"]["text"]  # the tiny set has no native frames
    for name in ("report.md", "pr_act.png", "pr_acc.png", "tsne_enc.png", "tokens_enc_bank.npy"):
        assert (out / name).stat().st_size > 0, name
    report = (out / "report.md").read_text()
    assert "| chance |" in report and "| best constant |" in report
    assert "| enc |" in report and "text` skipped" in report


def test_per_bin_act_precision_averages_to_the_balanced_one(evaluated):
    r, out = evaluated
    pb = r["act_per_bin"]
    assert sum(pb["queries"]) == r["n_queries"] and sum(pb["bank"]) == r["n_bank"]
    for name, m in r["methods"].items():
        vals = [v for v, n in zip(pb["p_at_1"][name], pb["queries"]) if n]
        assert sum(vals) / len(vals) == pytest.approx(m["act"]["p_at_1_balanced"]), name
    assert "ACT P@1 per steer bin" in (out / "report.md").read_text()
