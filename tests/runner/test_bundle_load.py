"""load_bundle: the parts load, appended experiences are read back with their tokens, a bad append log is refused."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from workbench.bundle import BundleError
from workbench.runner.bundle import load_bundle


@pytest.fixture
def bundle(tiny_bundle_parts, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_parts[0], dst)
    return dst


def test_append_then_reload(bundle):
    b = load_bundle(bundle)
    exps, tokens = b.memory()
    n = len(exps)
    assert tokens.shape == (n, b.embedder.dim) and b.k == 1  # the k its LLM was trained on
    e = exps[0]
    e.id = "drive/test/0#reflection"
    e.origin = "reflection"
    tok = np.arange(b.embedder.dim, dtype=np.float32)
    assert b.append(e, tok, {"config": "t"}) and not b.append(e, tok)  # the same id twice: written once
    b.close()
    b2 = load_bundle(bundle)
    exps2, tokens2 = b2.memory()
    assert len(exps2) == n + 1 and exps2[-1].id == e.id and np.allclose(tokens2[-1], tok)
    assert len(b2.memory(include_appended=False)[0]) == n
    with pytest.raises(BundleError, match="part memory: token of .* has 3 values"):
        b2.append(e, np.zeros(3))


def test_append_log_with_a_wrong_token_width_is_refused(bundle):
    exp = json.loads((bundle / "memory" / "bank.jsonl").read_text().splitlines()[0])
    line = {"id": "x#reflection", "experience": {**exp, "id": "x#reflection"}, "token": [0.0, 1.0, 2.0]}
    (bundle / "memory" / "appended.jsonl").write_text(json.dumps(line) + "\n")
    with pytest.raises(BundleError, match="appended.jsonl record 1 .*64-value 'token'"):
        load_bundle(bundle)


@pytest.mark.parametrize("version", ["fast-v4", "fast-v4-terse", "fast-v4-paper"])
def test_runner_renders_the_layout_the_llm_was_trained_on(bundle, version):
    from workbench.agent.prompts import layout_of, system_prompt
    from workbench.export.bundle import prompt_templates
    from workbench.runner.fast import prompt_messages

    layout = layout_of(version)
    t = prompt_templates(version)
    assert t["version"] == version and t["layout"] == layout and t["system_prompt"] == system_prompt(layout)
    exps, _ = load_bundle(bundle).memory()
    msgs = prompt_messages(exps[0], exps[1:4], layout)
    assert [m["role"] for m in msgs] == ["system", "user"] and msgs[0]["content"] == system_prompt(layout)
    assert exps[1].description in msgs[1]["content"]
