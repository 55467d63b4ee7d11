"""Every evaluation is registered once: its subcommand, flags and results keys come from the registry, and each
entry points at a real module, config and function."""

from __future__ import annotations

import dataclasses
import importlib
import json

import pytest

from workbench.cli import build_parser, main, subcommands
from workbench.evaluate.registry import EVALUATIONS
from workbench.testing.tiny_contrastive import make_tiny_contrastive
from workbench.testing.tiny_sft import make_tiny_sft


@pytest.mark.parametrize("name", sorted(EVALUATIONS))
def test_entry_points_at_a_module_config_and_function(name):
    ev = EVALUATIONS[name]
    mod = importlib.import_module(ev.module)
    fields = {f.name for f in dataclasses.fields(getattr(mod, ev.config))}
    assert callable(getattr(mod, ev.run))
    assert {f.field for f in ev.flags} | set(ev.needs_one_of) <= fields
    assert "out" in fields and ev.results_keys


def test_eval_subcommands_are_the_registry():
    assert set(subcommands(subcommands(build_parser())["eval"])) == set(EVALUATIONS)


def test_results_have_the_registered_keys(tmp_path, capsys):
    con = make_tiny_contrastive(tmp_path / "con", {"train": 3, "val": 1})
    assert main(["eval", "retrieval", "--bank", f"{con}:train", "--queries", f"{con}:val", "--out",
                 str(tmp_path / "r"), "baselines=[random,ego]", "tsne=false"]) == 0
    r = json.loads((tmp_path / "r" / "results.json").read_text())
    assert EVALUATIONS["retrieval"].results_keys <= set(r)

    sft = make_tiny_sft(tmp_path / "mem")
    rows = [json.loads(line) for line in (sft / "val.jsonl").read_text().splitlines()]
    preds = tmp_path / "p.jsonl"
    preds.write_text("".join(json.dumps({"id": r["id"], "prediction": r["messages"][-1]["content"]}) + "\n"
                             for r in rows))
    assert main(["eval", "llm", "--data", str(sft), "--predictions", str(preds), "--out", str(tmp_path / "l"),
                 "ablation=[]"]) == 0
    r = json.loads((tmp_path / "l" / "results.json").read_text())
    assert EVALUATIONS["llm"].results_keys <= set(r) and r["accuracy"] == 1.0
    # neither a model nor predictions: refused before any work
    assert main(["eval", "llm", "--data", str(sft), "--out", str(tmp_path / "x")]) == 2
    assert "pass --model or --predictions" in capsys.readouterr().err
