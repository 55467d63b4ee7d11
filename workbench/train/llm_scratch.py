"""The CPU recipe's from-scratch pieces: a Qwen-style BPE tokenizer trained on the SFT text and a small Qwen2
causal LM built from a config, both saved and reloaded through ``from_pretrained`` like a real checkpoint.

* :func:`train_tokenizer` — byte-level BPE trained with ``tokenizers`` on given texts, Qwen2's pre-tokenizer
  (its split regex: single digits, so numbers are read digit by digit), Qwen's special tokens
  (``<|endoftext|>`` pad, ``<|im_start|>``, ``<|im_end|>`` eos) and a ChatML chat template.
* :func:`build_model` — a ``Qwen2ForCausalLM`` with random weights from :class:`ScratchModelConfig`.

Chat templates: ``CHATML_TEMPLATE`` is Qwen2-Instruct's (also the scratch model's); ``QWEN15_TEMPLATE`` is
Qwen1.5-Chat's, which ends the *last* assistant turn without ``<|im_end|>`` — a template that never shows the
model where to stop, the reason the SFT recipe renders its own prompt/completion view (see ``train/llm.py``).
Tests use the same builders with these templates (and TRL's copy of Qwen2.5's) for family-shaped tiny models.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from workbench.errors import ConfigError

SPECIAL_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
#: Qwen2's pre-tokenizer split (tokenizer.json of every Qwen2/2.5 checkpoint).
QWEN2_SPLIT_REGEX = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|"
                     r"\s*[\r\n]+|\s+(?!\S)|\s+")

CHATML_TEMPLATE = (
    "{% for message in messages %}{% if loop.first and messages[0]['role'] != 'system' %}"
    "{{ '<|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n' }}{% endif %}"
    "{{'<|im_start|>' + message['role'] + '\\n' + message['content'] + '<|im_end|>' + '\\n'}}{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\\n' }}{% endif %}")

QWEN15_TEMPLATE = (
    "{% for message in messages %}{% if loop.first and messages[0]['role'] != 'system' %}"
    "{{ '<|im_start|>system\\nYou are a helpful assistant<|im_end|>\\n' }}{% endif %}"
    "{{'<|im_start|>' + message['role'] + '\\n' + message['content']}}"
    "{% if (loop.last and add_generation_prompt) or not loop.last %}{{ '<|im_end|>' + '\\n'}}{% endif %}"
    "{% endfor %}{% if add_generation_prompt and messages[-1]['role'] != 'assistant' %}"
    "{{ '<|im_start|>assistant\\n' }}{% endif %}")


@dataclass
class ScratchModelConfig:
    """A small Qwen2 architecture for from-scratch training (sizes in units, not bytes)."""

    vocab_size: int = 1024  # BPE vocabulary including the special tokens
    hidden_size: int = 192
    intermediate_size: int = 512
    num_hidden_layers: int = 4
    num_attention_heads: int = 4
    num_key_value_heads: int = 2
    max_position_embeddings: int = 2048
    rope_theta: float = 10000.0
    tie_word_embeddings: bool = True
    attention_bias: bool = True  # Qwen2 has biases on q/k/v
    tokenizer_texts: int = 4000  # training texts the BPE is trained on (0: all)

    def validate(self) -> None:
        if self.hidden_size % self.num_attention_heads or self.num_attention_heads % self.num_key_value_heads:
            raise ConfigError("model.scratch: hidden_size must divide by num_attention_heads, and heads by kv heads")
        if self.vocab_size < 300:
            raise ConfigError("model.scratch.vocab_size must be >= 300 (256 bytes + special tokens + merges)")


def train_tokenizer(texts: Iterable[str], out_dir: str | os.PathLike, vocab_size: int = 1024,
                    chat_template: str = CHATML_TEMPLATE) -> Any:
    """Train a Qwen-style byte-level BPE on ``texts``, save it to ``out_dir`` and return it reloaded with
    ``AutoTokenizer`` (deterministic for the same texts)."""
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import AutoTokenizer, PreTrainedTokenizerFast

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(QWEN2_SPLIT_REGEX), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=SPECIAL_TOKENS, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(texts, trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                                   extra_special_tokens=SPECIAL_TOKENS[1:2])
    fast.chat_template = chat_template
    fast.model_max_length = 32768
    fast.save_pretrained(out)
    return AutoTokenizer.from_pretrained(out)


def qwen2_config(cfg: ScratchModelConfig, tokenizer: Any) -> Any:
    """A ``Qwen2Config`` of ``cfg``'s sizes whose vocabulary and special ids match ``tokenizer``."""
    from transformers import Qwen2Config

    return Qwen2Config(
        vocab_size=len(tokenizer), hidden_size=cfg.hidden_size, intermediate_size=cfg.intermediate_size,
        num_hidden_layers=cfg.num_hidden_layers, num_attention_heads=cfg.num_attention_heads,
        num_key_value_heads=cfg.num_key_value_heads, max_position_embeddings=cfg.max_position_embeddings,
        rope_parameters={"rope_type": "default", "rope_theta": cfg.rope_theta},
        tie_word_embeddings=cfg.tie_word_embeddings, pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.eos_token_id, bos_token_id=tokenizer.convert_tokens_to_ids("<|endoftext|>"))


def build_model(cfg: ScratchModelConfig, tokenizer: Any, seed: int = 0) -> Any:
    """A randomly initialised ``Qwen2ForCausalLM`` (float32) for ``tokenizer``."""
    import torch
    from transformers import GenerationConfig, Qwen2ForCausalLM

    torch.manual_seed(seed)
    model = Qwen2ForCausalLM(qwen2_config(cfg, tokenizer))
    model.generation_config = GenerationConfig(eos_token_id=tokenizer.eos_token_id,
                                               pad_token_id=tokenizer.pad_token_id, do_sample=False)
    return model


def save_tiny_causal_lm(out_dir: str | os.PathLike, texts: Iterable[str], cfg: ScratchModelConfig | None = None,
                        chat_template: str = CHATML_TEMPLATE, seed: int = 0, multi_head: bool = False) -> Path:
    """Tokenizer + random Qwen2 model saved in ``out_dir`` (a local "checkpoint" for LoRA tests and benches).

    ``multi_head``: full multi-head attention and untied embeddings, as in Qwen1.5 checkpoints; else grouped
    query attention and tied embeddings, as in Qwen2.5-0.5B/1.5B."""
    cfg = cfg or ScratchModelConfig(vocab_size=800, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                    num_attention_heads=4, num_key_value_heads=4 if multi_head else 2,
                                    tie_word_embeddings=not multi_head)
    tok = train_tokenizer(texts, out_dir, cfg.vocab_size, chat_template)
    model = build_model(cfg, tok, seed)
    model.save_pretrained(out_dir)
    return Path(out_dir)


def family_chat_template(family: str) -> str:
    """The chat template of a model family: ``chatml`` (Qwen2-Instruct, the scratch model), ``qwen1.5``
    (Qwen1.5-Chat) or ``qwen2.5`` (Qwen2.5-Instruct, read from TRL's stored copy of the original)."""
    if family == "chatml":
        return CHATML_TEMPLATE
    if family == "qwen1.5":
        return QWEN15_TEMPLATE
    if family == "qwen2.5":
        import trl

        return (Path(trl.__file__).parent / "chat_templates" / "qwen2_5.jinja").read_text(encoding="utf-8")
    raise ConfigError(f"unknown chat-template family {family!r} (chatml | qwen1.5 | qwen2.5)")


def save_family_tiny_lm(out_dir: str | os.PathLike, texts: Iterable[str], family: str, seed: int = 0) -> Path:
    """A tiny random model shaped like ``family``'s checkpoints (qwen1.5: multi-head attention, untied
    embeddings; qwen2.5/chatml: grouped-query attention, tied) with that family's chat template."""
    return save_tiny_causal_lm(out_dir, texts, chat_template=family_chat_template(family), seed=seed,
                               multi_head=family == "qwen1.5")
