"""``workbench bench train-vlm`` writes its JSON with collation share, samples/s and memory per family."""

import json

import pytest

from workbench.cli import main


def test_bench_train_vlm_writes_json(tmp_path):
    out = tmp_path / "v.json"
    assert main(["bench", "train-vlm", "--family", "internvl", "--steps", "2", "--batch", "2", "--threads", "1",
                 "--out", str(out), "lora.r=4"]) == 0
    res = json.loads(out.read_text())
    r = res["runs"]["internvl"]
    assert r["steps"] == 2 and r["step_s"] > 0 and r["samples_per_s"] > 0 and r["tokens_per_s"] > 0
    assert 0 < r["collate_share"] < 1 and r["collate_s_per_step"] > 0
    assert r["collate_share"] == pytest.approx(r["collate_s_per_step"] / r["step_s"], rel=0.01)
    assert r["samples_per_s"] == pytest.approx(2 / r["step_s"], rel=0.05)
    assert 0 < r["trainable"] < r["params"] and r["process_peak_rss_mb"] > 100
    assert res["ratios"]["within_goal"]["internvl"] == (r["collate_share"] <= 0.10)
    assert list(res["runs"]) == ["internvl"]  # --family picks the runs
