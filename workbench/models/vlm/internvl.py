"""Native (transformers, ``-hf``) InternVL as a VLM family: everything the workbench knows about it.

* **Box text** (inside ``<box>…</box>``): ``[[x1, y1, x2, y2]]`` normalised to 0–1000 (``round(v / size *
  1000)``, half to even, clipped), independent of any resize; a point is ``[[x, y]]``.
* **Image geometry**: ``GotOcr2ImageProcessor`` never feeds the file's own size: it stretches the image to one
  448-px tile (``crop_to_patches`` off, the recipe's default) or to the grid of at most ``max_patches`` tiles
  whose aspect ratio is closest to the image's (``get_optimal_tiled_canvas``: ties go to more tiles while they
  cover less than twice the image's area), plus a thumbnail tile when there is more than one; its ViT cuts
  the tiles into 14-px patches and a 0.5 pixel shuffle merges them 2×2 (``patch_multiple`` 28, a property of
  the tiles). Only the file's aspect ratio reaches the model (it picks the grid), so the builder writes the
  source's ratio exactly and does not round the sides (:meth:`InternVL.written_size`): rounding a 160×352
  simulator view to 196×448 instead of 204×448 would flip the grid from 1×2 to 2×5 tiles (770 -> 2818 tokens
  per image). The tile grid, and so the token count, is computed from the written file.
* **Image tokens**: 256 ``<IMG_CONTEXT>`` per tile + ``<img>`` / ``</img>`` (the two tokens the processor
  wraps around each image's expansion). A 448×252 file with tiling: 2×1 tiles + thumbnail = 770 tokens.
* **Chat layout**: ChatML; an image part renders as ``<IMG_CONTEXT>\\n``, which the processor expands to
  ``<img>`` + 256 × tiles ``<IMG_CONTEXT>`` + ``</img>``; the answer ends with ``<|im_end|>``; greedy
  generation stops there.
* **Processor settings**: per call, ``crop_to_patches`` and ``max_patches`` — the processor turns tiling on at
  call time unless told otherwise, so training, generation and the export's smoke check all pass the model's
  own; no pixel bounds.
* **Model layout**: vision tower ``model.vision_tower``, projector ``model.multi_modal_projector``, language
  model ``model.language_model`` (the LoRA targets).
* **Tiny test model** (:meth:`InternVL.build_tiny`): ``InternVLProcessor`` with 56-px tiles (4 tokens per tile)
  over a tokenizer carrying InternVL's named image tokens (:data:`TINY_NAMED_TOKENS`), Qwen2 text (hidden 64,
  2 layers), a 2-layer vision tower of width 32.

This module imports nothing of the package it is in (the registry, ``workbench.models.vlm``, imports it).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from workbench.agent.box_coords import aspect_kept_size, from_1000, to_1000
from workbench.errors import ConfigError

TILE = 448
TILE_TOKENS = 256
PATCH_MULTIPLE = 28  # 14-px patches, 2×2 pixel shuffle
TINY_TILE_PX = 56
_NUM = r"\s*(-?\d+(?:\.\d+)?)\s*"

#: The native InternVL tokenizer's named special tokens (``InternVLProcessor`` reads them off the tokenizer).
TINY_NAMED_TOKENS = {"start_image_token": "<img>", "end_image_token": "</img>",
                     "context_image_token": "<IMG_CONTEXT>", "video_token": "<video>"}
TINY_SPECIAL_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", *TINY_NAMED_TOKENS.values()]
#: InternVL-hf's ChatML layout for the tiny model: an image part becomes ``<IMG_CONTEXT>\n`` (the processor
#: expands it); assistant turns inside ``{% generation %}``.
TINY_CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{%- if message['content'] is string -%}{%- set content = message['content'] -%}"
    "{%- else -%}{%- set content = namespace(t='') -%}"
    "{%- for part in message['content'] -%}"
    "{%- if part['type'] == 'image' -%}{%- set content.t = content.t + '<IMG_CONTEXT>\\n' -%}"
    "{%- elif part['type'] == 'video' -%}{%- set content.t = content.t + '<video>\\n' -%}"
    "{%- elif part['type'] == 'text' -%}{%- set content.t = content.t + part['text'] -%}{%- endif -%}"
    "{%- endfor -%}{%- set content = content.t -%}{%- endif -%}"
    "{%- if message['role'] == 'assistant' -%}"
    "{{ '<|im_start|>assistant\\n' }}{% generation %}{{ content + '<|im_end|>' }}{% endgeneration %}{{ '\\n' }}"
    "{%- else -%}"
    "{{ '<|im_start|>' + message['role'] + '\\n' + content + '<|im_end|>\\n' }}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{ '<|im_start|>assistant\\n' }}{%- endif -%}"
)


def grid(width: int, height: int, max_tiles: int = 12, min_tiles: int = 1, tile: int = TILE) -> tuple[int, int]:
    """(columns, rows) of tiles the native InternVL image processor cuts an image into: the same rule as
    ``transformers``' ``get_optimal_tiled_canvas`` (module docstring)."""
    grids = sorted(((c, r) for c in range(1, max_tiles + 1) for r in range(1, max_tiles + 1)
                    if min_tiles <= c * r <= max_tiles), key=lambda g: g[0] * g[1])
    aspect = width / height
    area = width * height
    best, best_diff = (1, 1), float("inf")
    for g in grids:
        diff = abs(aspect - g[0] / g[1])
        if diff < best_diff:
            best, best_diff = g, diff
        elif diff == best_diff and area > 0.5 * tile * tile * g[0] * g[1]:
            best = g
    return best


def tiles(width: int, height: int, max_tiles: int = 12, tile: int = TILE) -> int:
    """Tiles (thumbnail included) the native InternVL processor feeds for one image when it tiles."""
    c, r = grid(width, height, max_tiles, tile=tile)
    return c * r + (1 if c * r > 1 else 0)


class InternVL:
    """Native InternVL (InternVL2.5 / InternVL3 ``-hf`` checkpoints); module docstring."""

    name = box_format = "internvl"
    hub_model = "OpenGVLab/InternVL3-1B-hf"
    lf_template: str | None = "intern_vl"
    swift_template = "internvl_hf"
    # LLaMA-Factory tiles by aspect ratio with this, as the builder counted the image tokens (and ms-swift does)
    lf_options: tuple[str, ...] = ("crop_to_patches: true",)
    model_class: str | None = "InternVLForConditionalGeneration"
    model_types: tuple[str, ...] = ("internvl",)
    vision, projector, language = "model.vision_tower", "model.multi_modal_projector", "model.language_model"
    patch_multiple = PATCH_MULTIPLE
    native_resolution = False  # every image is resampled to 448-px tiles
    has_pixel_bounds = False
    boxes_in_resized_pixels = False
    image_wrap_tokens = 2  # <img> and </img>
    image_placeholder = "<IMG_CONTEXT>\n"
    turn_end = "<|im_end|>"
    assistant_header = "<|im_start|>assistant\n"
    generation: dict = {"do_sample": False}  # greedy: evaluation scores one deterministic answer
    box_pattern = re.compile(rf"\s*\[\s*\[{_NUM},{_NUM},{_NUM},{_NUM}\]\s*\]\s*")

    # ----------------------------------------------------------------------------------- box text
    def format_box(self, xyxy: Sequence[float], size: tuple[int, int], **_: Any) -> str:
        (x1, y1, x2, y2), (w, h) = xyxy, size
        return f"[[{to_1000(x1, w)}, {to_1000(y1, h)}, {to_1000(x2, w)}, {to_1000(y2, h)}]]"

    def format_point(self, xy: Sequence[float], size: tuple[int, int], **_: Any) -> str:
        return f"[[{to_1000(xy[0], size[0])}, {to_1000(xy[1], size[1])}]]"

    def unformat_box(self, coords: Sequence[float], size: tuple[int, int], **_: Any) -> list[float]:
        return from_1000(coords, size)

    def box_description(self, min_pixels: int, max_pixels: int) -> str:
        return "`[[x1, y1, x2, y2]]` on 0–1000"

    # ----------------------------------------------------------------------------------- geometry
    def written_size(self, width: int, height: int, image_size: int, min_pixels: int,
                     max_pixels: int) -> tuple[int, int]:
        """Longest side ``image_size``, the source's aspect ratio to the pixel (module docstring: the processor
        stretches every image to its tiles, and the ratio picks them)."""
        return aspect_kept_size(width, height, image_size)

    def geometry_description(self, image_size: int, min_pixels: int, max_pixels: int,
                             written: set[tuple[int, int]]) -> str:
        if all(w % self.patch_multiple == 0 and h % self.patch_multiple == 0 for w, h in written):
            return f"longest side {image_size} px rounded to the model family's patch multiple, aspect ratio kept"
        return (f"longest side {image_size} px, aspect ratio kept to the pixel (sides not rounded: the InternVL processor "
                f"stretches every image to {TILE}-px tiles, and the ratio picks the grid)")

    def image_tokens(self, size: tuple[int, int], *, min_pixels: int, max_pixels: int, max_tiles: int) -> int:
        """Tokens of one file with the processor's tiling into at most ``max_tiles`` (what the card's trainer
        commands feed: they turn tiling on), wrap tokens included."""
        return TILE_TOKENS * tiles(size[0], size[1], max_tiles) + self.image_wrap_tokens

    # ----------------------------------------------------------------------------------- processor / model
    def processor_kwargs(self, crop_to_patches: bool, max_patches: int) -> dict:
        return {"crop_to_patches": crop_to_patches, "max_patches": max_patches}

    def set_pixel_bounds(self, processor: Any, min_pixels: int, max_pixels: int) -> None:
        raise ConfigError(f"{self.name}: the processor has no pixel bounds (it resizes to {TILE}-px tiles)")

    def pixel_bounds(self, processor: Any) -> tuple[int, int] | None:
        return None

    def build_tiny(self, out_dir: str | Path, make_tokenizer: Callable[..., Any], seed: int = 0,
                   min_pixels: int = 56 * 56, max_pixels: int = 224 * 224,
                   init_std: float | None = None) -> tuple[Any, Any]:
        """Save and reload the tiny random model and processor (module docstring; ``min_pixels`` /
        ``max_pixels`` are ignored: the processor has tiles, not bounds); returns (model, processor)."""
        import torch
        from transformers import (
            AutoProcessor,
            GotOcr2ImageProcessor,
            InternVLConfig,
            InternVLForConditionalGeneration,
            InternVLProcessor,
            InternVLVideoProcessor,
        )

        out, px = Path(out_dir), TINY_TILE_PX
        tok = make_tokenizer(out / "_tokenizer", special_tokens=TINY_SPECIAL_TOKENS, chat_template=TINY_CHAT_TEMPLATE,
                             named_tokens=TINY_NAMED_TOKENS)
        seq = (px // 14) ** 2 // 4
        size = {"height": px, "width": px}
        proc = InternVLProcessor(image_processor=GotOcr2ImageProcessor(size=size, crop_to_patches=False),
                                 video_processor=InternVLVideoProcessor(size=size), tokenizer=tok,
                                 image_seq_length=seq, chat_template=TINY_CHAT_TEMPLATE)
        proc.save_pretrained(out)
        proc = AutoProcessor.from_pretrained(out)
        tok = proc.tokenizer
        ids = {"pad_token_id": tok.pad_token_id, "eos_token_id": tok.convert_tokens_to_ids(self.turn_end),
               "bos_token_id": None, **({"initializer_range": init_std} if init_std else {})}
        text = {"model_type": "qwen2", "vocab_size": len(tok), "hidden_size": 64, "intermediate_size": 128,
                "num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 2,
                "max_position_embeddings": 4096, "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0},
                "tie_word_embeddings": False, **ids}
        vision = {"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 64,
                  "image_size": [px, px], "patch_size": [14, 14]}
        cfg = InternVLConfig(text_config=text, vision_config=vision, image_token_id=proc.image_token_id,
                             image_seq_length=seq, downsample_ratio=0.5, tie_word_embeddings=False)
        torch.manual_seed(seed)
        InternVLForConditionalGeneration(cfg).save_pretrained(out)
        return InternVLForConditionalGeneration.from_pretrained(out), proc


INTERNVL = InternVL()
