"""workbench export bundle: contents, recomputed tokens, inspect, and every refusal (hash, size, missing file or
part, dimension, prompt version)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from workbench.bundle import MANIFEST, BundleError, _file_table, verify_bundle
from workbench.cli import main


@pytest.fixture
def bundle_copy(tiny_bundle_parts, tmp_path):
    bundle, _ = tiny_bundle_parts
    dst = tmp_path / "b"
    shutil.copytree(bundle, dst)
    return dst


def _rewrite_manifest(root, **changes):
    m = json.loads((root / MANIFEST).read_text())
    for k, v in changes.items():
        m[k] = v
    m["files"] = _file_table(root)  # the files as they are now: only the check under test can fail
    (root / MANIFEST).write_text(json.dumps(m))


def test_bundle_contents_and_tokens(tiny_bundle_parts, tmp_path, capsys):
    from workbench.agent.prompts import PROMPT_VERSION, system_prompt
    from workbench.models.embed import write_bank_tokens

    bundle, parts = tiny_bundle_parts
    m = verify_bundle(bundle)
    assert m["schema_version"] == 1 and m["prompt"]["version"] == PROMPT_VERSION
    assert m["prompt"]["system_prompt"] == system_prompt()
    # k is the LLM's: the tiny bank's SFT examples show one memory (fewshot.k=1), or none (the default 30 % share)
    assert m["retrieval"] == {"k": 1, "k_source": "llm", "trained_k": 1, "metric": "cosine", "index": "exact",
                              "key": "tokens", "token_dim": 64}
    assert m["parts"]["llm"]["export"]["prompt_layout"] == "compact" and m["parts"]["llm"]["export"]["k_values"] == [0, 1]
    assert m["meta_actions"] == ["AC", "DC", "LCL", "LCR", "IDLE", "STOP"] and len(m["ego_state_layout"]) == 9
    assert m["parts"]["encoder"]["train_config"]["recipe"] == "scene_encoder"
    assert m["parts"]["llm"]["train_config"]["recipe"] == "fast_llm"
    assert m["parts"]["memory"]["build_config"]["memory"]["teacher"] == "analytic"
    for rel in ("encoder/encoder.safetensors", "memory/bank.jsonl", "memory/tokens.npy", "llm/model.safetensors",
                "llm/tokenizer.json"):
        assert rel in m["files"] and len(m["files"][rel]["sha256"]) == 64
    # The bank's tokens are this encoder's embedding of each record's logged frame.
    info = write_bank_tokens(parts["memory"], parts["encoder"], tmp_path / "t.npy")
    assert info["rows"] == m["parts"]["memory"]["records"] == len(np.load(bundle / "memory" / "tokens.npy"))
    np.testing.assert_allclose(np.load(bundle / "memory" / "tokens.npy"), np.load(tmp_path / "t.npy"), atol=1e-5)
    assert main(["inspect", str(bundle), "--check"]) == 0
    out = capsys.readouterr().out
    assert "retrieval   k=1 (llm; LLM trained at k=1) metric=cosine index=exact" in out
    assert "every file matches its sha256" in out


def test_export_refuses_a_non_empty_folder(tiny_bundle_parts, tmp_path, capsys):
    _, parts = tiny_bundle_parts
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("mine")
    rc = main(["export", "bundle", "--encoder", str(parts["encoder"]), "--memory", str(parts["memory"]), "--llm",
               str(parts["llm"]), "--out", str(tmp_path / "x")])
    assert rc == 2 and "not empty" in capsys.readouterr().err
    assert (tmp_path / "x" / "keep.txt").read_text() == "mine"


def test_modified_file_is_refused(bundle_copy):
    p = bundle_copy / "encoder" / "encoder.safetensors"
    data = bytearray(p.read_bytes())
    data[-1] ^= 0xFF  # same size, different content
    p.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="part encoder: file encoder/encoder.safetensors was modified"):
        verify_bundle(bundle_copy)
    verify_bundle(bundle_copy, check_hashes=False)  # sizes alone do not see it; hashes do


def test_truncated_and_missing_files_are_refused(bundle_copy, capsys):
    p = bundle_copy / "llm" / "model.safetensors"
    original = p.read_bytes()
    p.write_bytes(original[:100])
    with pytest.raises(BundleError, match="part llm: file llm/model.safetensors is truncated"):
        verify_bundle(bundle_copy)
    p.write_bytes(original)
    (bundle_copy / "memory" / "stats.json").unlink()
    with pytest.raises(BundleError, match="part memory: file memory/stats.json is missing"):
        verify_bundle(bundle_copy, check_hashes=False)
    assert main(["inspect", str(bundle_copy)]) == 2
    assert "memory/stats.json is missing" in capsys.readouterr().err


def test_dimension_mismatch_is_refused(bundle_copy):
    tokens = np.load(bundle_copy / "memory" / "tokens.npy")
    np.save(bundle_copy / "memory" / "tokens.npy", np.zeros((len(tokens), 32), np.float32))
    _rewrite_manifest(bundle_copy)
    with pytest.raises(BundleError, match=r"part memory: memory/tokens.npy has shape \(\d+, 32\), the encoder's "
                                          r"tokens are 64-d"):
        verify_bundle(bundle_copy)


def test_prompt_version_mismatch_and_missing_part_are_refused(bundle_copy):
    m = json.loads((bundle_copy / MANIFEST).read_text())
    parts = dict(m["parts"])
    parts["llm"] = {**parts["llm"], "prompt_version": "fast-v0"}
    _rewrite_manifest(bundle_copy, parts=parts)
    with pytest.raises(BundleError, match="part llm: prompt version mismatch: .*'fast-v0'"):
        verify_bundle(bundle_copy)
    parts.pop("llm")
    _rewrite_manifest(bundle_copy, parts=parts)
    with pytest.raises(BundleError, match="part 'llm' is missing"):
        verify_bundle(bundle_copy)
    (bundle_copy / MANIFEST).unlink()
    with pytest.raises(BundleError, match="no manifest.json"):
        verify_bundle(bundle_copy)


def test_export_refuses_a_truncated_or_unsealed_bank(tiny_bundle_parts, tmp_path, capsys):
    from workbench.errors import LogError
    from workbench.export.bundle import export_bundle

    _, parts = tiny_bundle_parts
    bank = tmp_path / "mem"
    shutil.copytree(parts["memory"], bank)
    lines = (bank / "bank.jsonl").read_text().splitlines(keepends=True)
    (bank / "bank.jsonl").write_text("".join(lines[:-2]))  # two records lost
    with pytest.raises(LogError, match="changed since the build"):
        export_bundle(parts["encoder"], bank, parts["llm"], tmp_path / "b1")
    (bank / "manifest.json").unlink()  # no manifest at all: an unfinished build
    with pytest.raises(LogError, match="an unfinished build"):
        export_bundle(parts["encoder"], bank, parts["llm"], tmp_path / "b2")
    assert not (tmp_path / "b1").exists() and not (tmp_path / "b2").exists()


def test_a_half_precision_bundle_halves_the_weights_and_decides_the_same(tiny_bundle_parts, tmp_path):
    import torch
    from safetensors import safe_open

    from workbench.export.bundle import export_bundle
    from workbench.runner.bundle import load_bundle
    from workbench.runner.fast import InProcessLLM

    full, parts = tiny_bundle_parts
    half = tmp_path / "half"
    m = export_bundle(parts["encoder"], parts["memory"], full / "llm", half, dtype="float16")
    assert m["weights_dtype"] == "float16" and verify_bundle(half)["weights_dtype"] == "float16"
    for rel in ("encoder/encoder.safetensors", "llm/model.safetensors"):
        with safe_open(str(half / rel), framework="pt") as fh:
            assert {fh.get_tensor(k).dtype for k in fh.keys()} <= {torch.float16, torch.int64, torch.bool}, rel
        ratio = m["files"][rel]["bytes"] / json.loads((full / MANIFEST).read_text())["files"][rel]["bytes"]
        assert 0.45 < ratio < 0.55, (rel, ratio)
    assert np.load(half / "memory" / "tokens.npy").dtype == np.float16
    # The runner reads it in float32: the same tokens to half precision, the same greedy answers.
    b16, b32 = load_bundle(half), load_bundle(full)
    (_, t16), (_, t32) = b16.memory(), b32.memory()
    assert t16.dtype == np.float32 and np.abs(t16 - t32).max() < 2e-2 * np.abs(t32).max()
    llm16, llm32 = InProcessLLM(b16.llm_dir, max_new_tokens=24), InProcessLLM(b32.llm_dir, max_new_tokens=24)
    assert next(llm16.model.parameters()).dtype == torch.float32
    prompts = [[{"role": "system", "content": "Decide."}, {"role": "user", "content": f"Scene {i}: a car ahead."}]
               for i in range(4)]
    assert llm16.complete_many(prompts) == llm32.complete_many(prompts)
    b16.close(), b32.close()
