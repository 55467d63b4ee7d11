"""``workbench bench train-llm`` writes its JSON with collation share, tokens/s and memory for both runs."""

import json

from workbench.cli import main


def test_bench_train_llm_writes_json(tmp_path):
    out = tmp_path / "b.json"
    assert main(["bench", "train-llm", "--steps", "2", "--threads", "1", "--out", str(out),
                 "model.scratch.hidden_size=64", "model.scratch.num_hidden_layers=2",
                 "model.scratch.intermediate_size=128", "model.scratch.vocab_size=600"]) == 0
    res = json.loads(out.read_text())
    for name in ("cpu_recipe", "tiny_lora"):
        r = res[name]
        assert r["steps"] == 2 and r["step_s"] > 0 and r["tokens_per_s"] > 0
        assert 0 < r["collate_share"] < 1 and r["collate_s_per_step"] > 0
        assert r["process_peak_rss_mb"] > 100
    assert res["tiny_lora"]["trainable"] < res["tiny_lora"]["params"]  # only the adapter trains
    assert res["cpu_recipe"]["trainable"] == res["cpu_recipe"]["params"]  # full fine-tuning
