"""``workbench bench llm-sampling``: one epoch's padding per sampling from the Trainer's own sampler, and
interleaved step times, written as JSON."""

import json

import pytest

from workbench.bench.llm_sampling import bench_sampling
from workbench.cli import main
from workbench.testing.tiny_sft import make_tiny_sft

TINY = ["model.scratch.hidden_size=64", "model.scratch.num_hidden_layers=2", "model.scratch.intermediate_size=128",
        "model.scratch.vocab_size=600", "model.scratch.num_attention_heads=4", "model.scratch.num_key_value_heads=2",
        "optim.global_batch_size=4", "optim.per_device_batch_size=4", "data.balance=none"]


@pytest.fixture(scope="module")
def sft(tmp_path_factory):
    return make_tiny_sft(tmp_path_factory.mktemp("mem"), k=1)


def test_sorting_mega_batches_takes_padding_out(sft):
    variants = {"random": ["train.sampling=random"],
                "mega_4": ["train.sampling=group_by_length", "train.group_batches=4"],
                "mega_16": ["train.sampling=group_by_length", "train.group_batches=16"]}
    res = bench_sampling(str(sft), steps=1, rounds=2, threads=1, overrides=TINY, variants=variants)
    v = res["variants"]
    assert v["random"]["batches"] == v["mega_4"]["batches"] > 1
    assert v["random"]["padding_share"] > v["mega_4"]["padding_share"] >= v["mega_16"]["padding_share"] >= 0
    assert v["random"]["attention_cost_vs_unpadded"] > v["mega_4"]["attention_cost_vs_unpadded"] >= 1
    for name in variants:
        assert len(v[name]["step_s_rounds"]) == 2 and v[name]["step_s"] > 0
    ratios = res["ratios_vs_random"]
    assert ratios["random"] == {"step_s": 1.0, "padded_tokens": 1.0, "attention_cost": 1.0}
    assert ratios["mega_4"]["padded_tokens"] < 1


def test_the_command_writes_json(sft, tmp_path):
    out = tmp_path / "b.json"
    assert main(["bench", "llm-sampling", "--data", str(sft), "--steps", "1", "--rounds", "1", "--threads", "1",
                 "--out", str(out), *TINY]) == 0
    res = json.loads(out.read_text())
    assert set(res["variants"]) == {"random", "mega_batches_8", "group_by_length_50"}
    assert res["variants"]["group_by_length_50"]["overrides"] == ["train.sampling=group_by_length"]


def test_variants_from_the_command_line(sft, tmp_path):
    from workbench.commands.bench import parse_variants
    from workbench.errors import ConfigError

    assert parse_variants([]) is None
    assert parse_variants(["a=", "b=x.y=1,x.z=2"]) == {"a": [], "b": ["x.y=1", "x.z=2"]}
    for bad in (["a"], ["=x.y=1"], ["a=", "a="], ["a=x.y"]):
        with pytest.raises(ConfigError, match="--variant"):
            parse_variants(bad)
    out = tmp_path / "v.json"
    assert main(["bench", "llm-sampling", "--data", str(sft), "--steps", "1", "--rounds", "1", "--threads", "1",
                 "--variant", "gqa=", "--variant", "mha=model.scratch.num_key_value_heads=4", "--out", str(out),
                 *TINY]) == 0
    res = json.loads(out.read_text())
    assert list(res["variants"]) == ["gqa", "mha"] and res["variants"]["mha"]["overrides"] == [
        "model.scratch.num_key_value_heads=4"]
    assert res["ratios_vs_gqa"]["mha"]["padded_tokens"] == 1.0  # same data, same sampler


def test_padding_is_counted_per_micro_batch(sft):
    # one global batch of 4 sorted into micro-batches of 2: less padding, the same steps and examples per step
    variants = {"b4": ["train.sampling=random"],
                "m2_sorted": ["optim.per_device_batch_size=2", "train.sampling=group_by_length",
                              "train.group_batches=2"]}
    v = bench_sampling(str(sft), steps=1, rounds=1, threads=1, overrides=TINY, variants=variants)["variants"]
    assert v["b4"]["batches"] == v["m2_sorted"]["batches"] and v["m2_sorted"]["micro_batches"] == 2 * v["b4"]["batches"]
    assert v["m2_sorted"]["padding_share"] < v["b4"]["padding_share"]
    assert v["m2_sorted"]["padded_tokens_per_step"] < v["b4"]["padded_tokens_per_step"]
