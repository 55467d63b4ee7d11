"""sigma_act, the ACT positives' |Δsteer| bound, has one source: the contrastive set's manifest. Training and
evaluation read it from there unless a value is set, and say which they used."""

from __future__ import annotations

import copy
import json

import pytest

from workbench.cli import main
from workbench.errors import ConfigError
from workbench.evaluate.retrieval import RetrievalEvalConfig, evaluate_retrieval
from workbench.testing.tiny_contrastive import TINY_RECIPE, make_tiny_contrastive
from workbench.train.data import load_contrastive_split
from workbench.train.harness import train


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """A tiny contrastive set built with sigma_act=0.1 (the default is 0.04)."""
    return make_tiny_contrastive(tmp_path_factory.mktemp("wide") / "con", {"train": 4, "val": 2}, sigma_act=0.1)


def test_loader_carries_the_sets_sigma_act(wide):
    assert load_contrastive_split(wide, "train").sigma_act == pytest.approx(0.1)
    assert load_contrastive_split(wide, "train").subset([0, 1]).sigma_act == pytest.approx(0.1)


@pytest.mark.parametrize("setting, want, source", [(None, 0.1, "dataset manifest"), (0.02, 0.02, "moco.sigma_act")])
def test_training_reads_sigma_act_from_the_set_unless_set(wide, tmp_path, setting, want, source):
    recipe = copy.deepcopy(TINY_RECIPE)
    recipe["data"]["dataset"] = str(wide)
    recipe["run"]["output_dir"] = str(tmp_path / "enc")
    recipe["optim"]["epochs"] = 1
    if setting is not None:
        recipe["moco"]["sigma_act"] = setting
    summary = train(recipe)
    assert summary["sigma_act"] == pytest.approx(want) and summary["sigma_act_source"] == source


def test_eval_reads_sigma_act_from_the_set(wide, tmp_path):
    out = tmp_path / "out"
    argv = ["eval", "retrieval", "--bank", f"{wide}:train", "--queries", f"{wide}:val", "--out", str(out),
            "baselines=[random,ego]", "tsne=false"]
    assert main(argv) == 0
    assert json.loads((out / "results.json").read_text())["sigma_act"] == pytest.approx(0.1)
    assert main([*argv, "sigma_act=0.04"]) == 0
    assert json.loads((out / "results.json").read_text())["sigma_act"] == pytest.approx(0.04)


def test_eval_refuses_bank_and_queries_with_different_sigma_act(wide, tmp_path):
    narrow = make_tiny_contrastive(tmp_path / "narrow", {"train": 2, "val": 1})
    with pytest.raises(ConfigError, match="define ACT positives differently"):
        evaluate_retrieval(RetrievalEvalConfig(bank=f"{narrow}:train", queries=f"{wide}:val", out=str(tmp_path / "o"),
                                               baselines=["random"], tsne=False))
