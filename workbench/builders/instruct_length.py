"""Length of every instruction sample in tokens, image tokens included, so no trainer cuts one silently.

* **Image tokens** are always exact: the target family's processor rule for the written file
  (:func:`workbench.builders.vlm_images.image_tokens`).
* **Text tokens**: with ``InstructConfig.tokenizer`` (a local tokenizer folder) the chat-formatted sample is
  tokenized (``method: "tokenizer"``); each ``<image>`` becomes ``<|vision_start|><|image_pad|><|vision_end|>``
  when the tokenizer has Qwen's vision tokens and the pad is counted once per image token, which is exactly
  what the Qwen2/2.5-VL processor feeds the model.
* Without a tokenizer the text is **estimated** (``method: "estimate"``) by :func:`estimate_text_tokens`, an
  upper bound for Qwen2/Qwen2.5 and InternVL2.5/3 tokenizers on this data: one token per digit (those
  tokenizers split numbers into digits), one per punctuation mark or symbol, ``ceil(len / 3)`` per run of
  letters (English words average about 1.3 tokens), plus 8 per message for the chat template's role markers.
  The card says which method measured a build.
"""

from __future__ import annotations

import math
import re
from typing import Any

from workbench.builders.vlm_images import image_tokens

IMAGE_TOKEN = "<image>"
_PIECES = re.compile(r"\d|[A-Za-z]+|[^\sA-Za-z\d]")
TEMPLATE_TOKENS_PER_MESSAGE = 8


def load_tokenizer(path: str) -> Any:
    """The tokenizer folder of ``InstructConfig.tokenizer`` (local files only; transformers imported on demand,
    it is slow to import and only token counting needs it)."""
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(path, local_files_only=True)


def estimate_text_tokens(text: str) -> int:
    """Upper-bound estimate of the tokens of ``text`` (module docstring)."""
    n = 0
    for piece in _PIECES.findall(text):
        n += math.ceil(len(piece) / 3) if piece[0].isalpha() else 1
    return n


def measure(messages: list[dict], image_sizes: list[tuple[int, int]], cfg: Any, tok: Any | None) -> dict:
    """``{"num_tokens", "answer_tokens", "image_tokens", "method"}`` of one sample (module docstring)."""
    img = sum(image_tokens(s, cfg) for s in image_sizes)
    if tok is None:
        plain = [m["content"].replace(IMAGE_TOKEN, "") for m in messages]
        text = sum(estimate_text_tokens(c) + TEMPLATE_TOKENS_PER_MESSAGE for c in plain)
        answer = sum(estimate_text_tokens(m["content"]) + 2 for m in messages if m["role"] == "assistant")
        return {"num_tokens": text + img, "answer_tokens": answer, "image_tokens": img, "method": "estimate"}
    qwen = tok.convert_tokens_to_ids("<|image_pad|>") not in (None, tok.unk_token_id)
    repl = "<|vision_start|><|image_pad|><|vision_end|>" if qwen else ""
    plain_msgs = [{"role": m["role"], "content": m["content"].replace(IMAGE_TOKEN, repl)} for m in messages]
    if getattr(tok, "chat_template", None):
        text = tok.apply_chat_template(plain_msgs, tokenize=False)
    else:
        text = "\n".join(m["content"] for m in plain_msgs)
    n = len(tok(text, add_special_tokens=False)["input_ids"])
    answer = sum(len(tok(m["content"], add_special_tokens=False)["input_ids"])
                 for m in plain_msgs if m["role"] == "assistant")
    placeholders = 3 * len(image_sizes) if qwen else 0
    return {"num_tokens": n + img - placeholders, "answer_tokens": answer, "image_tokens": img, "method": "tokenizer"}


def recommended_cutoff(max_tokens: int) -> int:
    """A ``cutoff_len`` / ``max_length`` above the longest sample: the next multiple of 256 at least 64
    tokens above it (room for a template's extra markers)."""
    return 256 * math.ceil((max_tokens + 64) / 256)
