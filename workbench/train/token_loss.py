"""A weighted per-token loss for the LLM recipe: the answer's digit tokens can weigh less than its words.

Why: a model trained from scratch on a few million tokens does not learn to copy D's numbers into R (induction
needs far more data), so it guesses them. In the CPU recipe's answers the digits are 12 % of the tokens and 90 %
of the loss (1.5 nats each against 0.02 for the rest, measured on 120 held-out answers), so their guessing
drowns the gradient of the verdict words ("too close", "over the limit") that the decision follows.
``train.digit_loss_weight`` < 1 scales the digits' token losses; 1 is the plain mean of TRL's trainer.

The loss is ``sum(weight * nll) / n`` with ``n`` the label tokens of the whole (accumulated, all-rank) batch, as
Trainer normalises its own, so gradient accumulation and DDP give the same step as one large batch.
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


class WeightedTokenSFTTrainer(SFTTrainer):
    """TRL's ``SFTTrainer`` with a per-vocabulary-id weight on each label token's loss."""

    def __init__(self, *args: Any, token_weights: torch.Tensor, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.token_weights = token_weights.to(self.args.device)  # once, not at every step

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        labels = inputs["labels"]
        outputs = model(**{k: v for k, v in inputs.items() if k != "labels"}, use_cache=False)
        logits = outputs.logits[:, :-1].float()
        target = labels[:, 1:]
        mask = target != -100
        safe = target.clamp(min=0)
        nll = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), safe.reshape(-1), reduction="none")
        weights = self.token_weights[safe] * mask
        n = num_items_in_batch if num_items_in_batch is not None else mask.sum()
        loss = (nll.view_as(target) * weights).sum() / torch.as_tensor(n, device=nll.device).clamp(min=1)
        if self.args.average_tokens_across_devices and num_items_in_batch is not None:
            loss = loss * self.accelerator.num_processes  # DDP averages the gradients; the count was global
        mode = "train" if model.training else "eval"
        with torch.no_grad():
            correct = ((logits.argmax(-1) == target) & mask).sum()
            self._metrics[mode]["mean_token_accuracy"].append((correct / mask.sum().clamp(min=1)).item())
        return (loss, outputs) if return_outputs else loss
