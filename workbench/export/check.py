"""What every export shares: its info file, its error and the reload check (the exported folder's next-token
logits against the in-memory source model, then one generation)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from transformers import GenerationConfig

from workbench.errors import WorkbenchError

EXPORT_INFO = "workbench_export.json"


class ExportError(WorkbenchError):
    """The exported folder does not load or does not behave like the model it was made from."""


def generation_config(model: Any, tok: Any, max_new_tokens: int) -> Any:
    """Greedy decoding that stops at the tokenizer's end-of-sequence token, ``max_new_tokens`` at most."""
    base = getattr(model, "generation_config", None)
    gen = GenerationConfig.from_dict(base.to_dict()) if base is not None else GenerationConfig()
    gen.eos_token_id, gen.pad_token_id = tok.eos_token_id, tok.pad_token_id
    gen.do_sample, gen.max_new_tokens = False, max_new_tokens
    for k in ("temperature", "top_p", "top_k"):  # sampling knobs contradict greedy decoding
        setattr(gen, k, None)
    return gen


def compare_and_generate(out: Path, model: Any, reference: Any, enc: Any, atol: float,
                         **generate_kwargs: Any) -> tuple[float, Any]:
    """(max abs next-token logit difference, generated ids) of the reloaded ``model`` against the in-memory
    ``reference`` on input ``enc``; non-finite or differing logits and a failing generation raise ExportError."""
    with torch.inference_mode():
        got = model(**enc).logits[0, -1].float()
        want = reference.eval()(**enc).logits[0, -1].float()
        if not torch.isfinite(got).all():
            raise ExportError(f"{out}: the reloaded model gives non-finite logits")
        diff = float((got - want).abs().max())
        if diff > atol:
            raise ExportError(f"{out}: reloaded logits differ from the source model by {diff:.3g} (> {atol:g})")
        try:
            ids = model.generate(**enc, **generate_kwargs)[0, enc["input_ids"].shape[1]:]
        except Exception as e:
            raise ExportError(f"{out}: generation fails: {type(e).__name__}: {e}") from e
    return diff, ids
