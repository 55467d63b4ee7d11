"""The LLM recipe's own token loss: the LM head applied at the answer positions only, and optionally a weight per
token so that the answer's digits can weigh less than its words.

Why the head on the answer only (``train.answer_logits_only``): TRL's SFT loss scores only the label positions on
Triton devices, but every position elsewhere (CPU), and its chunked kernel also computes entropy and top-1 for each
of them. A k = 0 memory example is ~270 prompt tokens and ~125 answer tokens, so on CPU two thirds of that work is
thrown away; the model's own ``logits_to_keep`` projects only the positions whose next token is a label.

Why digit weights (``train.digit_loss_weight`` < 1): a model trained from scratch on a few million tokens is slow
to learn to copy D's numbers into R, so it guesses them. The digits are a small share of an answer's tokens but
most of its loss, so their guessing drowns the gradient of the verdict words ("too close", "over the limit")
that the decision follows.

The loss is ``sum(weight * nll) / n`` with ``n`` the label tokens of the whole (accumulated, all-rank) batch, as
TRL normalises its own, so gradient accumulation and DDP give the same step as one large batch, and with every
weight 1 it is TRL's loss (tested).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from trl import SFTTrainer

DIGITS = "0123456789"


def digit_token_weights(tokenizer: Any, digit_weight: float) -> torch.Tensor:
    """A weight per vocabulary id: ``digit_weight`` for tokens made of digits only, 1 for the rest."""
    weights = torch.ones(len(tokenizer))
    for token, idx in tokenizer.get_vocab().items():
        text = tokenizer.convert_tokens_to_string([token]).strip()
        if text and all(ch in DIGITS for ch in text):
            weights[idx] = digit_weight
    return weights


class AnswerLossSFTTrainer(SFTTrainer):
    """TRL's ``SFTTrainer`` whose loss projects the answer positions only, each label token's loss optionally
    weighted by its vocabulary id (``token_weights``; None: all 1)."""

    def __init__(self, *args: Any, token_weights: torch.Tensor | None = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.token_weights = None if token_weights is None else token_weights.to(self.args.device)  # once

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        labels = inputs["labels"]
        # position t predicts token t + 1: project the positions whose next token is a label in any row (a 1-D
        # index, as transformers' causal LMs take it; with micro-batches of one, exactly the answer)
        positions = (labels[:, 1:] != -100).any(0).nonzero().squeeze(1)
        outputs = model(**{k: v for k, v in inputs.items() if k != "labels"}, use_cache=False,
                        logits_to_keep=positions)
        target = labels[:, 1:][:, positions]
        mask = target != -100
        logp = outputs.logits.float()[mask].log_softmax(-1)  # (label tokens, vocab); the metrics reuse it
        target = target[mask]
        nll = F.nll_loss(logp, target, reduction="none")  # = cross_entropy of the logits
        if self.token_weights is not None:
            nll = nll * self.token_weights[target]
        n = num_items_in_batch if num_items_in_batch is not None else target.numel()
        loss = nll.sum() / torch.as_tensor(n, device=nll.device).clamp(min=1)
        if self.args.average_tokens_across_devices and num_items_in_batch is not None:
            loss = loss * self.accelerator.num_processes  # DDP averages the gradients; the count was global
        mode = "train" if model.training else "eval"
        with torch.no_grad():  # TRL's two metrics, over the label tokens
            count = max(target.numel(), 1)
            self._metrics[mode]["entropy"].append(float(-(logp.exp() * logp).sum()) / count)
            self._metrics[mode]["mean_token_accuracy"].append(float((logp.argmax(-1) == target).sum()) / count)
        return (loss, outputs) if return_outputs else loss
