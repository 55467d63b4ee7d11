"""The k a bundle retrieves is the k its fast LLM was trained on: a model trained at k = 0 drives at k = 0 unless
another k is asked for, and an asked-for k that differs from training is recorded, never silent."""

from __future__ import annotations

import json

import pytest

from workbench.cli import main
from workbench.export.bundle import export_bundle, retrieval_k
from workbench.testing.tiny_sft import make_tiny_sft, train_tiny_fast_llm


@pytest.fixture(scope="module")
def k0_bundle(tiny_bundle_parts, tmp_path_factory):
    """The tiny bundle's encoder and bank with a fast LLM trained on k = 0 prompts only."""
    _, parts = tiny_bundle_parts
    root = tmp_path_factory.mktemp("k0")
    llm = train_tiny_fast_llm(root / "llm", make_tiny_sft(root / "mem", k=0), epochs=1,
                              extra=["model.scratch.max_position_embeddings=4096"])
    info = json.loads((llm / "model" / "workbench_model.json").read_text())
    assert (info["k"], info["k_values"], info["k_zero_share"]) == (0, [0], 1.0)
    return export_bundle(parts["encoder"], parts["memory"], llm, root / "bundle"), root / "bundle", parts, llm


def test_export_takes_k_from_the_llm(k0_bundle, tmp_path):
    manifest, _, parts, llm = k0_bundle
    assert manifest["retrieval"]["k"] == 0 and manifest["retrieval"]["k_source"] == "llm"
    asked = export_bundle(parts["encoder"], parts["memory"], llm, tmp_path / "b3", k=3)["retrieval"]
    assert (asked["k"], asked["trained_k"], asked["k_source"]) == (3, 0, "requested (differs from training)")


def test_a_model_trained_at_k0_drives_at_k0_by_default(k0_bundle, tmp_path):
    _, bundle, _, _ = k0_bundle
    out = tmp_path / "drive"
    assert main(["drive", "--bundle", str(bundle), "--out", str(out), "--no-progress", "--episodes", "1",
                 "--steps", "3", "--configs", "fast_tokens", "llm.max_new_tokens=16"]) == 0
    r = json.loads((out / "results.json").read_text())
    assert (r["k"], r["trained_k"], r["k_differs_from_training"]) == (0, 0, False)
    steps = [json.loads(line) for f in (out / "steps" / "fast_tokens").glob("*.jsonl") for line in open(f)]
    assert steps and all(s["retrieved"] == [] for s in steps)  # no memories in any prompt


def test_retrieval_k_rules():
    assert retrieval_k(None, 0) == (0, "llm")
    assert retrieval_k(None, None) == (3, "default (the LLM records no k)")
    assert retrieval_k(2, 2) == (2, "requested")
    assert retrieval_k(5, 3) == (5, "requested (differs from training)")
