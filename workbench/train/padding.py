"""Right-padded training batches of a causal LM need no padding mask.

In a right-padded batch every real token comes before every pad, so causal attention alone keeps the real tokens
from seeing pads, positions are 0..n-1 either way, and the pads' own outputs are outside the loss (label -100):
the loss and its gradients are those of the masked batch. Without a mask transformers builds no 4-D mask and
calls SDPA with ``is_causal=True``, whose kernels skip the blocks above the diagonal (a GPU's SDPA may then pick
its flash kernel, which takes no mask).

The trainer's batch keeps its ``attention_mask`` (TRL counts tokens with it); a forward pre-hook on the model
drops it from the model call, only in training mode and only for a right-padded batch. Left-padded batches (as
in batched generation) keep their mask.
"""

from __future__ import annotations

from typing import Any

import torch


def is_right_padded(mask: torch.Tensor) -> bool:
    """True when every row of a (batch, length) 0/1 mask is ones then zeros."""
    return bool((mask[:, 1:] <= mask[:, :-1]).all())


def _drop_mask(module: torch.nn.Module, args: tuple, kwargs: dict) -> tuple[tuple, dict] | None:
    mask = kwargs.get("attention_mask")
    if not module.training or mask is None or mask.dim() != 2 or not is_right_padded(mask):
        return None
    return args, {**kwargs, "attention_mask": None}


def drop_right_padding_mask(model: torch.nn.Module) -> Any:
    """Hook ``model`` (the module the trainer calls) so that its training batches run without the padding mask;
    returns the hook handle (``.remove()`` undoes it)."""
    return model.register_forward_pre_hook(_drop_mask, with_kwargs=True)
