"""Length grouping in small mega-batches: every example once per epoch, each mega-batch sorted by length, batches
mixed across mega-batches, the recipe's Trainer using it, and config errors."""

from __future__ import annotations

import random

import pytest
import torch

from tests.train.test_llm import LORA_RECIPES, ON_CPU, RECIPES
from workbench.errors import ConfigError
from workbench.testing.tiny_sft import make_tiny_sft, sft_texts
from workbench.train.harness import Run, load_recipe_config
from workbench.train.llm_scratch import save_family_tiny_lm
from workbench.train.sampling import MegaBatchLengthSampler


def _lengths(n: int, seed: int = 0) -> list[int]:
    rng = random.Random(seed)
    return [rng.randint(50, 700) for _ in range(n)]


@pytest.mark.parametrize("mult", [1, 2, 4])
def test_each_mega_batch_is_a_length_sorted_draw(mult):
    lengths, batch = _lengths(203), 8
    sampler = MegaBatchLengthSampler(batch, lengths=lengths, generator=torch.Generator().manual_seed(0),
                                     mega_batch_mult=mult)
    order = list(sampler)
    assert sorted(order) == list(range(len(lengths)))  # each example once
    size = mult * batch
    for start in range(0, len(order), size):
        mega = [lengths[i] for i in order[start:start + size]]
        # transformers sorts each mega-batch longest first, then swaps the epoch's longest example to the front
        body = mega[1:] if start == 0 else mega
        assert body == sorted(body, reverse=True), (mult, start)
    if mult == 1:  # one batch per mega-batch: the same random draw as without grouping, only reordered inside
        assert order != sorted(order, key=lambda i: -lengths[i])


def test_small_mega_batches_keep_less_padding_than_random_and_more_mixing_than_transformers():
    lengths, batch = _lengths(4000, seed=1), 8

    def padding(order: list[int]) -> float:
        batches = [order[i:i + batch] for i in range(0, len(order) - batch + 1, batch)]
        padded = sum(max(lengths[i] for i in b) * len(b) for b in batches)
        return 1 - sum(lengths[i] for b in batches for i in b) / padded

    def spread(order: list[int]) -> float:  # mean length range inside a batch: how mixed batches are
        batches = [order[i:i + batch] for i in range(0, len(order) - batch + 1, batch)]
        return sum(max(lengths[i] for i in b) - min(lengths[i] for i in b) for b in batches) / len(batches)

    gen = torch.Generator().manual_seed(0)
    rand = torch.randperm(len(lengths), generator=gen).tolist()
    small = list(MegaBatchLengthSampler(batch, lengths=lengths, generator=gen, mega_batch_mult=4))
    big = list(MegaBatchLengthSampler(batch, lengths=lengths, generator=gen, mega_batch_mult=50))
    assert padding(small) < 0.5 * padding(rand)
    assert padding(big) < padding(small)
    assert spread(big) < spread(small) < spread(rand)


def test_the_recipe_trainer_uses_the_mega_batch_sampler(tmp_path):
    from workbench.train.llm import build_trainer

    sft = make_tiny_sft(tmp_path / "mem", k=0)
    model = save_family_tiny_lm(tmp_path / "model", sft_texts(sft), "qwen2.5")
    common = [f"model.path={model}", f"data.dataset={sft}", *ON_CPU, "optim.per_device_batch_size=2",
              "optim.global_batch_size=4"]
    _, cfg = load_recipe_config(RECIPES / LORA_RECIPES["qwen2.5"],
                             [*common, f"run.output_dir={tmp_path / 'a'}", "train.sampling=group_by_length",
                              "train.group_batches=3"])
    trainer = build_trainer(cfg, Run.open(cfg))[0]
    sampler = trainer._get_train_sampler()
    assert isinstance(sampler, MegaBatchLengthSampler) and sampler.mega_batch_mult == 3
    assert sampler.batch_size == 4  # the optimizer step's batch, as transformers groups it
    _, cfg = load_recipe_config(RECIPES / LORA_RECIPES["qwen2.5"],
                             [*common, f"run.output_dir={tmp_path / 'b'}", "train.sampling=group_by_length"])
    assert type(build_trainer(cfg, Run.open(cfg))[0]._get_train_sampler()).__name__ == "LengthGroupedSampler"


def test_group_batches_needs_length_grouping():
    with pytest.raises(ConfigError, match="group_batches"):
        load_recipe_config(RECIPES / "fast_llm_cpu.yaml", ["train.group_batches=4"])
    with pytest.raises(ConfigError, match="group_batches"):
        load_recipe_config(RECIPES / "fast_llm_cpu.yaml", ["train.sampling=group_by_length", "train.group_batches=-1"])
