"""Tiny, locally built models for tests (no hub access): a byte-level BPE tokenizer, a Qwen2.5-VL-style
processor and a random-weight Qwen2.5-VL model, all saved to disk and loaded back through
``from_pretrained`` — exactly the path real checkpoints take.

* :func:`build_tiny_tokenizer(out_dir)` — BPE trained with ``tokenizers`` on a small driving corpus.
  Special tokens: ``<|endoftext|>`` (pad/eos), ``<|im_start|>``, ``<|im_end|>``, ``<|vision_start|>``,
  ``<|vision_end|>``, ``<|image_pad|>``, ``<|video_pad|>``. ``<ref>``, ``</ref>``, ``<box>``, ``</box>`` are
  **non-special** added tokens (one id each, kept by ``skip_special_tokens=True``). The chat template is
  Qwen2.5-VL's layout (``<|im_start|>role\\n…<|im_end|>\\n``; a ``{"type": "image"}`` content part becomes
  ``<|vision_start|><|image_pad|><|vision_end|>``; a string content is used as is) with the assistant
  turn, ``<|im_end|>`` included, inside ``{% generation %}`` so ``return_assistant_tokens_mask`` works.
* :func:`build_tiny_qwen25vl_processor(out_dir, min_pixels, max_pixels)` — ``Qwen2_5_VLProcessor`` =
  that tokenizer + ``Qwen2VLImageProcessor`` (14-px patches, 2×2 merge, pixel bounds given) + video
  processor; returns the reloaded processor.
* :func:`build_tiny_qwen25vl_model`, :func:`build_tiny_qwen2vl_model`, :func:`build_tiny_internvl_model` — each
  family's tiny random-weight model and processor, as its module in :mod:`workbench.models.vlm` defines them
  (``build_tiny``), over this module's tokenizer; returns ``(model, processor)``. ``init_std``: the text
  ``initializer_range``; :data:`LEARNABLE_INIT_STD` makes a few LoRA steps visibly lower the loss.
* :func:`build_tiny_causal_lm(out_dir)` — a text-only ``Qwen2ForCausalLM`` (hidden 64, 2 layers) with its own
  tokenizer: the same BPE, Qwen's text special tokens only (``<|endoftext|>`` pad, ``<|im_start|>``,
  ``<|im_end|>`` eos) and a ChatML template (:data:`CHATML_TEMPLATE`, assistant turns inside
  ``{% generation %}``); saved and reloaded through ``AutoModelForCausalLM``/``AutoTokenizer``; returns
  ``(model, tokenizer)``.

A tiny vision backbone (torchvision ViT) is in :mod:`workbench.testing.tiny_vision`.

Everything is deterministic for a seed and takes a few seconds on one CPU core.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from workbench.models.vlm import get_family
from workbench.models.vlm.qwen2_vl import TINY_CHAT_TEMPLATE, TINY_SPECIAL_TOKENS

SPECIAL_TOKENS = TINY_SPECIAL_TOKENS  # the Qwen family module's: one definition
TEXT_SPECIAL_TOKENS = SPECIAL_TOKENS[:3]
REF_TOKENS = ["<ref>", "</ref>", "<box>", "</box>"]

CHAT_TEMPLATE = TINY_CHAT_TEMPLATE

#: Qwen2's ChatML layout for text: ``<|im_start|>role\ncontent<|im_end|>\n``, a default system turn.
CHATML_TEMPLATE = (
    "{%- for message in messages -%}"
    "{%- if loop.first and message['role'] != 'system' -%}"
    "{{ '<|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n' }}"
    "{%- endif -%}"
    "{%- if message['role'] == 'assistant' -%}"
    "{{ '<|im_start|>assistant\\n' }}{% generation %}{{ message['content'] + '<|im_end|>' }}{% endgeneration %}"
    "{{ '\\n' }}"
    "{%- else -%}"
    "{{ '<|im_start|>' + message['role'] + '\\n' + message['content'] + '<|im_end|>\\n' }}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{ '<|im_start|>assistant\\n' }}{%- endif -%}"
)

_CORPUS = """Ego is going straight at 5.0 m/s. The ego vehicle is turning left. Critical objects: a car 12 m ahead
in the ego lane, moving in the same direction. A red traffic light ahead matters while going straight: stop before
the stop line. A stop sign on the right matters while going straight: stop at the intersection. A pedestrian on the
right is crossing from left to right; slow down and yield. A truck in the left lane could cut in. Oncoming traffic,
stationary, accelerating, decelerating, constant, approaching, receding. In CAM_FRONT, CAM_FRONT_LEFT,
CAM_FRONT_RIGHT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT. Summary: Elaboration: Object 1: semantic: spatial: motion:
reasoning: What are objects to the front of the ego car? There are two barriers and many cars in front of the ego
car. What actions could the ego vehicle take? Brake gently to a stop. Frame 1 2 3 4 5 (current). 0123456789 [ ] ( ) ,
. : ; - _ / """


def build_tiny_tokenizer(out_dir: str | Path, vocab_size: int = 800, *, special_tokens: list[str] = SPECIAL_TOKENS,
                         chat_template: str = CHAT_TEMPLATE, named_tokens: dict[str, str] | None = None) -> Any:
    """Train, save and reload the tiny tokenizer (see the module docstring); returns the reloaded one.
    ``special_tokens[0]`` is the pad token; ``<|im_end|>`` is the eos token; ``named_tokens`` (attribute ->
    token, e.g. InternVL's ``start_image_token``) become named special tokens of the saved tokenizer."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import AutoTokenizer, PreTrainedTokenizerFast

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=special_tokens, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator([_CORPUS] * 4, trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token=special_tokens[0],
                                   extra_special_tokens=special_tokens[1:], **(named_tokens or {}))
    fast.add_tokens(REF_TOKENS, special_tokens=False)
    fast.chat_template = chat_template
    fast.save_pretrained(out)
    return AutoTokenizer.from_pretrained(out)


def build_tiny_qwen25vl_processor(out_dir: str | Path, min_pixels: int = 56 * 56, max_pixels: int = 448 * 448) -> Any:
    """Save and reload a ``Qwen2_5_VLProcessor`` with the tiny tokenizer and the given pixel bounds."""
    from transformers import AutoProcessor, Qwen2_5_VLProcessor, Qwen2VLImageProcessor, Qwen2VLVideoProcessor

    out = Path(out_dir)
    tok = build_tiny_tokenizer(out / "_tokenizer")
    size = {"shortest_edge": min_pixels, "longest_edge": max_pixels}
    image_processor = Qwen2VLImageProcessor(size=size, patch_size=14, merge_size=2, temporal_patch_size=2)
    video_processor = Qwen2VLVideoProcessor(size=size, patch_size=14, merge_size=2, temporal_patch_size=2)
    proc = Qwen2_5_VLProcessor(image_processor=image_processor, tokenizer=tok, video_processor=video_processor,
                               chat_template=CHAT_TEMPLATE)
    proc.save_pretrained(out)
    return AutoProcessor.from_pretrained(out)


#: ``initializer_range`` that makes a tiny random model learnable by LoRA in a few steps: at transformers'
#: default 0.02 its logits are nearly uniform (std ~0.2), and LoRA on the layers cannot move them far.
LEARNABLE_INIT_STD = 0.25


def build_tiny_causal_lm(out_dir: str | Path, seed: int = 0) -> tuple[Any, Any]:
    """Save and reload a random-weight tiny ``Qwen2ForCausalLM`` and its ChatML tokenizer; returns (model, tokenizer)."""
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer, Qwen2Config, Qwen2ForCausalLM

    out = Path(out_dir)
    tok = build_tiny_tokenizer(out, special_tokens=TEXT_SPECIAL_TOKENS, chat_template=CHATML_TEMPLATE)
    config = Qwen2Config(vocab_size=len(tok), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=2048,
                         rope_parameters={"rope_type": "default", "rope_theta": 10000.0}, tie_word_embeddings=True,
                         pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id,
                         bos_token_id=tok.convert_tokens_to_ids("<|endoftext|>"))
    torch.manual_seed(seed)
    Qwen2ForCausalLM(config).save_pretrained(out)
    return AutoModelForCausalLM.from_pretrained(out), AutoTokenizer.from_pretrained(out)


# ------------------------------------------------------------------------------------------ VLM families
def _family_tiny(name: str, out_dir: str | Path, seed: int, min_pixels: int, max_pixels: int,
                 init_std: float | None) -> tuple[Any, Any]:
    """The family module's tiny model (``workbench.models.vlm``: one definition per family), over this module's
    tiny tokenizer."""
    return get_family(name).build_tiny(out_dir, build_tiny_tokenizer, seed, min_pixels, max_pixels, init_std=init_std)


def build_tiny_qwen25vl_model(out_dir: str | Path, seed: int = 0, min_pixels: int = 56 * 56,
                              max_pixels: int = 224 * 224, init_std: float | None = None) -> tuple[Any, Any]:
    """Save and reload a random-weight tiny Qwen2.5-VL model and its processor; returns (model, processor)."""
    return _family_tiny("qwen2.5-vl", out_dir, seed, min_pixels, max_pixels, init_std)


def build_tiny_qwen2vl_model(out_dir: str | Path, seed: int = 0, min_pixels: int = 56 * 56,
                             max_pixels: int = 224 * 224, init_std: float | None = None) -> tuple[Any, Any]:
    """Save and reload a random-weight tiny ``Qwen2VLForConditionalGeneration`` with its processor."""
    return _family_tiny("qwen2-vl", out_dir, seed, min_pixels, max_pixels, init_std)


def build_tiny_internvl_model(out_dir: str | Path, seed: int = 0, init_std: float | None = None) -> tuple[Any, Any]:
    """Save and reload a random-weight tiny native ``InternVLForConditionalGeneration`` (56-px tiles) with its
    ``InternVLProcessor``; returns (model, processor)."""
    return _family_tiny("internvl", out_dir, seed, 56 * 56, 224 * 224, init_std)
