"""``workbench eval llm``: metrics of a predictions file checked by hand; a trained tiny model evaluated with
the memory ablation (exemplars never from the query's episode)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from workbench.agent.prompts import answer_text
from workbench.cli import main
from workbench.evaluate.decision_metrics import score
from workbench.evaluate.llm import LLMEvalConfig, evaluate_llm
from workbench.testing.tiny_sft import make_tiny_sft, train_tiny_fast_llm
from workbench.train.sft_data import answer, load_sft_rows


@pytest.fixture(scope="module")
def sft(tmp_path_factory) -> Path:
    return make_tiny_sft(tmp_path_factory.mktemp("mem"), k=1)


def test_score_by_hand():
    t = ["AC", "AC", "DC", "STOP", "IDLE", "IDLE"]
    p = ["AC", "DC", "DC", None, "IDLE", "AC"]
    m = score(t, p)
    assert m["accuracy"] == pytest.approx(3 / 6) and m["parse_failure_rate"] == pytest.approx(1 / 6)
    assert m["majority_class_rate"] == pytest.approx(2 / 6)
    assert m["per_class"]["AC"] == {"precision": 0.5, "recall": 0.5, "support": 2, "predicted": 2}
    assert m["per_class"]["DC"]["precision"] == 0.5 and m["per_class"]["DC"]["recall"] == 1.0
    assert m["per_class"]["STOP"]["recall"] == 0.0 and m["per_class"]["LCL"]["support"] == 0
    mat = np.asarray(m["confusion"]["matrix"])
    assert mat.sum() == 6 and mat[m["confusion"]["rows"].index("STOP"), -1] == 1  # INVALID column


def test_predictions_file_is_scored_with_the_shared_parser(sft, tmp_path):
    rows = load_sft_rows(sft, "val")
    preds = []
    for i, r in enumerate(rows):
        target = answer(r).rsplit("\n", 1)[1]
        if i < 12:
            text = answer(r)  # exact answer
        elif i < 16:
            text = f"**Reasoning:** because.\n**Decision:** {'AC' if target != 'AC' else 'DC'}"  # wrong, parseable
        elif i < 18:
            text = answer_text("unsure", "DC or STOP")  # ambiguous -> failure
        elif i < 20:
            text = "I would slow down."  # no decision section -> failure
        else:
            continue  # missing -> failure
        preds.append({"id": r["id"], "prediction": text})
    preds.append({"id": rows[0]["id"], "setting": "k0", "prediction": "## Reasoning\nx\n## Decision\nLCR"})
    pf = tmp_path / "preds.jsonl"
    pf.write_text("".join(json.dumps(p) + "\n" for p in preds))
    out = tmp_path / "eval"
    assert main(["eval", "llm", "--data", f"{sft}:val", "--predictions", str(pf), "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    n = len(rows)
    assert res["n"] == n == 24
    assert res["accuracy"] == pytest.approx(12 / n)
    assert res["parse_failure_rate"] == pytest.approx((2 + 2 + (n - 20)) / n)
    assert res["missing_predictions"] == n - 20
    assert set(res["per_class"]) == {"AC", "DC", "LCL", "LCR", "IDLE", "STOP"}
    assert sum(c["support"] for c in res["per_class"].values()) == n
    assert res["memory_ablation"]["k0"] == {"accuracy": 0.0, "parse_failure_rate": pytest.approx((n - 1) / n), "n": n}
    assert "skipped" in res["memory_ablation"]["ego"]
    assert (out / "confusion.png").read_bytes()[:4] == b"\x89PNG"
    assert "decision accuracy" in (out / "report.md").read_text()
    # This tiny bank's R cite no numbers (tests/evaluate/test_llm_diagnostics.py counts them). Per rule: every
    # example once, 12 right.
    diag = res["diagnostics"]
    assert diag["number_copy"] == {"rate": None, "numbers": 0, "answers": n}
    assert "first_wrong_check" not in diag  # a cited R has no checks to compare
    rules = diag["per_rule"]
    assert sum(v["n"] for v in rules.values()) == n and set(rules) == {"red", "lead", "clear", "cruise"}
    assert sum(v["n"] * v["accuracy"] for v in rules.values()) == pytest.approx(12)
    assert "| teacher rule |" in (out / "report.md").read_text()



def test_max_examples_are_spread_over_the_split(sft, tmp_path):
    """``max_examples=N`` scores N queries evenly spaced over the split (rows are in episode order, so the
    first N would be a few episodes): every 4th of 24 rows here."""
    rows = load_sft_rows(sft, "val")
    pf = tmp_path / "preds.jsonl"
    pf.write_text("".join(json.dumps({"id": r["id"], "prediction": answer(r)}) + "\n" for r in rows))
    out = tmp_path / "eval"
    assert main(["eval", "llm", "--data", f"{sft}:val", "--predictions", str(pf), "--out", str(out),
                 "max_examples=6"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["n"] == 6 and res["accuracy"] == 1.0
    scored = [json.loads(ln)["id"] for ln in (out / "predictions.jsonl").read_text().splitlines()]
    assert scored == [rows[i]["id"] for i in range(0, 24, 4)]

def test_trained_model_with_memory_ablation(sft, tmp_path):
    run = train_tiny_fast_llm(tmp_path / "run", sft)
    bank_rows = sum(1 for _ in (sft.parent / "bank.jsonl").open())
    tokens = tmp_path / "tokens.npy"
    np.save(tokens, np.random.default_rng(0).normal(size=(bank_rows, 8)).astype(np.float32))
    from workbench.agent.memory import MemoryBank

    bank = MemoryBank.load(sft.parent)
    bank.attach_tokens(np.load(tokens))
    bank.save(sft.parent, overwrite=True)  # token_index per experience, as the encoder's export writes it
    out = tmp_path / "eval"
    res = evaluate_llm(LLMEvalConfig(model=str(run), data=f"{sft}:val", out=str(out), tokens=str(tokens),
                                     max_new_tokens=64, batch_size=8, latency_examples=4, threads=1))
    assert res["n"] == 24 and res["latency_ms"]["n"] == 4 and res["latency_ms"]["p95"] >= res["latency_ms"]["mean"] > 0
    assert 5 < res["tokens_per_decision"] <= 64
    # It learnt the answer format on the tiny set (12 epochs of 48 examples); its decisions are not checked
    # here (the arithmetic of the metrics is, in the tests above; accuracy is measured on real data).
    assert res["parse_failure_rate"] <= 0.2, res
    abl = res["memory_ablation"]
    # the retrieval settings show the k the model was trained on (the tiny SFT set's k=1)
    assert (res["ablation_k"], res["ablation_k_source"], res["trained_k"]) == (1, "model", 1)
    assert set(abl) == {"k0", "text", "ego", "tokens", "random"}
    assert all("accuracy" in v and v["n"] == 24 for v in abl.values()), abl
    assert abl["k0"]["exemplar_vote_accuracy"] is None and 0 <= abl["ego"]["exemplar_vote_accuracy"] <= 1
    assert abl["k0"]["exemplar_agreement"] is None and 0 <= abl["ego"]["exemplar_agreement"] <= 1
    episode = {e.id: e.source_ref.episode_id for e in bank.experiences}
    split = {e.id: e.split for e in bank.experiences}
    fol = res["memory_following"]
    assert (fol["k"], fol["base"]) == (1, "tokens")  # k = 1: the own memory alone
    assert fol["own"]["n"] == fol["other"]["n"] == 24 and 0 <= fol["other"]["takeover_rate"] <= 1
    assert "## Memory following" in (out / "report.md").read_text()
    preds = [json.loads(ln) for ln in (out / "predictions.jsonl").read_text().splitlines()]
    assert len(preds) == 24 * 8
    assert sum(p["setting"].startswith("following:") for p in preds) == 48
    preds = [p for p in preds if not p["setting"].startswith("following:")]
    for p in preds:
        ex = p["exemplar_ids"]
        if p["setting"]:  # "": the SFT file's own prompts (a share of them built at k = 0)
            assert len(ex) == (0 if p["setting"] == "k0" else 1)
        assert all(episode[e] != episode[p["id"]] and split[e] == "train" for e in ex)


def test_ablation_k_comes_from_the_model_unless_asked():
    from workbench.evaluate.llm import ablation_k

    assert ablation_k(None, 3) == (3, "model")
    assert ablation_k(None, 0) == (3, "default (the model was trained at k=0)")
    assert ablation_k(None, None) == (3, "default (the model records no k)")
    assert ablation_k(5, 1) == (5, "requested")


def test_exemplar_agreement_counts_exemplars_sharing_the_target():
    from workbench.agent.memory import MemoryBank
    from workbench.evaluate.llm_memory import agreement as _agreement
    from workbench.testing.tiny_sft import tiny_experiences

    bank = MemoryBank(tiny_experiences({"train": 1}, frames=6))
    by = {e.decision: e.id for e in bank.experiences}  # one id per decision (AC, DC, IDLE)
    ex_ids = [[by["AC"], by["DC"]], [by["IDLE"], by["IDLE"]]]
    assert _agreement(ex_ids, ["AC", "IDLE"], bank) == 0.75  # 1 of 2, then 2 of 2
    assert _agreement([[], []], ["AC", "DC"], bank) is None



def test_encoder_tokens_and_memory_sizes(tiny_bundle_parts, tmp_path):
    _, parts = tiny_bundle_parts
    sft = parts["memory"] / "sft"
    split = "val" if (sft / "val.jsonl").exists() else "train"
    out = tmp_path / "eval"
    res = evaluate_llm(LLMEvalConfig(model=str(parts["llm"]), data=f"{sft}:{split}", out=str(out),
                                     encoder=str(parts["encoder"]), ablation=["k0", "tokens", "ego", "random"],
                                     memory_sizes=[3], max_new_tokens=24, max_examples=6, latency_examples=1,
                                     threads=1))
    abl = res["memory_ablation"]
    bank_rows = sum(1 for _ in (parts["memory"] / "bank.jsonl").open())
    tokens = np.load(out / "tokens_bank.npy")
    assert res["tokens"] == str(out / "tokens_bank.npy") and tokens.shape[0] == bank_rows
    assert set(abl) == {"k0", "tokens", "ego", "random", "tokens@3", "ego@3"}  # no size ablation of random
    assert abl["tokens@3"]["memory_size"] == 3 < abl["tokens"]["memory_size"] and abl["k0"]["memory_size"] == 0
    assert abl["tokens@3"]["method"] == "tokens" and abl["tokens"]["score_spread"]["spread"] is not None
    preds = [json.loads(ln) for ln in (out / "predictions.jsonl").read_text().splitlines()]
    small = {i for p in preds if p["setting"] in ("tokens@3", "ego@3") for i in p["exemplar_ids"]}
    assert 0 < len(small) <= 3  # every exemplar of both methods from the one 3-memory subset
    assert res["memory_size_plot"] == "memory_size.png" and (out / "memory_size.png").stat().st_size > 1000
    assert "memory_size.png" in (out / "report.md").read_text()
