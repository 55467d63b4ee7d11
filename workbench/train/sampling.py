"""Length grouping with a small mega-batch, for the LLM recipes' Trainer.

transformers' ``group_by_length`` sorts mega-batches of 50 batches by length, so a batch holds examples of one
length, which in memory SFT data means one rule (a lead-vehicle scene is longer than an empty road): the CPU
recipe scored lower with it. Sorting a mega-batch of a few batches still takes most of the padding out (memory SFT
examples at batch 8: 22 % padding at random, 8 % with 4 batches) while each batch stays a random draw of four.
``train.group_batches`` = N > 0 sorts mega-batches of N batches (transformers' ``mega_batch_mult``).
"""

from __future__ import annotations

from typing import Any

from transformers.trainer_pt_utils import LengthGroupedSampler, get_length_grouped_indices


class MegaBatchLengthSampler(LengthGroupedSampler):
    """transformers' ``LengthGroupedSampler`` with its mega-batch size (in batches) set instead of derived."""

    def __init__(self, *args: Any, mega_batch_mult: int, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.mega_batch_mult = mega_batch_mult

    def __iter__(self):
        return iter(get_length_grouped_indices(self.lengths, self.batch_size, mega_batch_mult=self.mega_batch_mult,
                                               generator=self.generator))


class MegaBatchMixin:
    """Put before a Trainer class: its ``group_by_length`` sampler sorts mega-batches of ``group_batches``."""

    group_batches: int = 0

    def _get_train_sampler(self, train_dataset: Any = None) -> Any:
        sampler = super()._get_train_sampler(train_dataset)
        if not isinstance(sampler, LengthGroupedSampler) or not self.group_batches:
            return sampler
        return MegaBatchLengthSampler(sampler.batch_size, lengths=sampler.lengths, generator=sampler.generator,
                                      mega_batch_mult=self.group_batches)


def with_mega_batches(trainer_cls: type, group_batches: int) -> type:
    """``trainer_cls`` whose length-grouped sampler sorts mega-batches of ``group_batches`` batches."""
    return type(f"MegaBatch{trainer_cls.__name__}", (MegaBatchMixin, trainer_cls), {"group_batches": group_batches})
