"""The Qwen VLM families: Qwen2-VL and Qwen2.5-VL (trained, evaluated and exported here) and Qwen-VL (v1, a
box format for ms-swift only), everything the workbench knows about them.

* **Box text** (inside ``<box>…</box>``): Qwen-VL and Qwen2-VL ``(x1,y1),(x2,y2)`` normalised to 0–1000
  (``round(v / size * 1000)``, half to even, clipped); Qwen2.5-VL ``[x1, y1, x2, y2]`` in **absolute pixels
  of the image as its processor resizes it** (:func:`smart_resize` of the file it is fed, with the build's
  min/max pixels), rounded and clipped to that image. Points (DriveLM c-tags) follow the same convention.
* **Image geometry**: ``Qwen2VLImageProcessor`` cuts 14-px patches and merges them 2×2, so it resizes every
  image to sides that are multiples of 28 with a total pixel count in ``[min_pixels, max_pixels]``
  (:func:`smart_resize`, the same rule as ``transformers``'). The builder writes the aspect-kept size pushed
  through that rule (:meth:`Qwen2VL.written_size`), so the processor feeds each file as written, the boxes are
  in its coordinates and the card's "rounded to the patch multiple" is true. Qwen-VL v1 resizes every image
  to a fixed 448², so its files keep the source's aspect ratio exactly and are not rounded.
* **Image tokens**: (h/14 · w/14)/4 ``<|image_pad|>`` of the resized image, plus ``<|vision_start|>`` /
  ``<|vision_end|>``; Qwen-VL: 256 + 2.
* **Chat layout**: ChatML (``<|im_start|>role\\n…<|im_end|>\\n``); an image part of a message renders as
  ``<|vision_start|><|image_pad|><|vision_end|>`` and the processor expands the pad; the answer ends with
  ``<|im_end|>``. Generation is greedy and stops there.
* **Processor settings**: the pixel bounds, ``image_processor.size = {"shortest_edge": min, "longest_edge":
  max}`` (what transformers 5 reads; ``min_pixels`` / ``max_pixels`` are deprecated aliases); no per-call
  arguments.
* **Model layout**: vision tower ``model.visual`` (frozen), projector ``model.visual.merger``, language model
  ``model.language_model`` (the LoRA targets).
* **Tiny test model** (:meth:`Qwen2VL.build_tiny`): the family's processor over a tokenizer carrying Qwen's
  vision tokens and a ChatML template (:data:`TINY_CHAT_TEMPLATE`), plus random weights (hidden 64, 2 layers;
  vision depth 2).

This module imports nothing of the package it is in (the registry, ``workbench.models.vlm``, imports it).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from workbench.agent.box_coords import aspect_kept_size, from_1000, normalize_1000
from workbench.errors import ConfigError

#: Qwen2-VL / Qwen2.5-VL image processor: 14 px patches merged 2×2, so sides are multiples of 28.
QWEN_FACTOR = 28
QWEN_DEFAULT_MIN_PIXELS = 56 * 56
QWEN_DEFAULT_MAX_PIXELS = 14 * 14 * 4 * 1280
_NUM = r"\s*(-?\d+(?:\.\d+)?)\s*"
_PAIR_RE = re.compile(rf"\s*\({_NUM},{_NUM}\)\s*,\s*\({_NUM},{_NUM}\)\s*")

#: The tiny test tokenizer's special tokens (the first is the pad token; ``<|im_end|>`` is the eos).
TINY_SPECIAL_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                       "<|image_pad|>", "<|video_pad|>"]
#: Qwen2.5-VL's chat layout for the tiny model: a ``{"type": "image"}`` part becomes
#: ``<|vision_start|><|image_pad|><|vision_end|>``, a string content is used as is; the assistant turn,
#: ``<|im_end|>`` included, sits inside ``{% generation %}`` so ``return_assistant_tokens_mask`` works.
TINY_CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{%- if loop.first and message['role'] != 'system' -%}"
    "{{ '<|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n' }}"
    "{%- endif -%}"
    "{%- if message['content'] is string -%}{%- set content = message['content'] -%}"
    "{%- else -%}{%- set content = namespace(t='') -%}"
    "{%- for part in message['content'] -%}"
    "{%- if part['type'] == 'image' -%}{%- set content.t = content.t + '<|vision_start|><|image_pad|><|vision_end|>' -%}"
    "{%- elif part['type'] == 'video' -%}{%- set content.t = content.t + '<|vision_start|><|video_pad|><|vision_end|>' -%}"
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


def smart_resize(height: int, width: int, factor: int = QWEN_FACTOR, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                 max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> tuple[int, int]:
    """``(height, width)`` the Qwen2-VL/2.5-VL image processor resizes an image to (pixels).

    The same rule as ``transformers``' ``smart_resize``: both sides multiples of ``factor``, total pixels
    within ``[min_pixels, max_pixels]``, aspect ratio kept as closely as possible.
    """
    if min(height, width) <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    if max(height, width) / min(height, width) > 200:
        raise ValueError(f"absolute aspect ratio must be smaller than 200, got {max(height, width) / min(height, width)}")
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


def qwen_image_tokens(height: int, width: int, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                      max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> int:
    """Number of ``<|image_pad|>`` tokens Qwen2/2.5-VL uses for an image of this size (fed as is)."""
    h, w = smart_resize(height, width, QWEN_FACTOR, min_pixels, max_pixels)
    return (h // 14) * (w // 14) // 4


def resized_size(fed_size: tuple[int, int], min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """(width, height) the processor resizes a file of ``fed_size = (width, height)`` to."""
    rh, rw = smart_resize(fed_size[1], fed_size[0], QWEN_FACTOR, min_pixels, max_pixels)
    return rw, rh


def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


def qwen25_pixels(xyxy: Sequence[float], size: tuple[int, int], fed_size: tuple[int, int] | None = None,
                  min_pixels: int = QWEN_DEFAULT_MIN_PIXELS, max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> list[int]:
    """Pixel xyxy on the original image (``size = (width, height)``) -> absolute pixels on the image the
    Qwen2.5-VL processor sees. ``fed_size`` is the size of the image file given to the processor (after
    any build-time resize; default: the original), which the processor then smart-resizes."""
    rw, rh = resized_size(fed_size or size, min_pixels, max_pixels)
    w, h = size
    sx, sy = rw / w, rh / h
    x1, y1, x2, y2 = xyxy
    return [int(_clip(round(x1 * sx), 0, rw)), int(_clip(round(y1 * sy), 0, rh)),
            int(_clip(round(x2 * sx), 0, rw)), int(_clip(round(y2 * sy), 0, rh))]


def _text_ids(tok: Any, init_std: float | None) -> dict:
    """Tiny text-config token ids from the tokenizer (not Qwen's 151k defaults) and the init scale."""
    ids = {"pad_token_id": tok.pad_token_id, "eos_token_id": tok.convert_tokens_to_ids("<|im_end|>"),
           "bos_token_id": None}
    return {**ids, **({"initializer_range": init_std} if init_std else {})}


def _vision_ids(tok: Any) -> dict:
    return {k: tok.convert_tokens_to_ids(t) for k, t in
            (("image_token_id", "<|image_pad|>"), ("video_token_id", "<|video_pad|>"),
             ("vision_start_token_id", "<|vision_start|>"), ("vision_end_token_id", "<|vision_end|>"))}


_TINY_TEXT = {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
              "num_key_value_heads": 2, "max_position_embeddings": 4096,
              "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]}}


class QwenVL:
    """Qwen-VL (v1): ``(x1,y1),(x2,y2)`` on 0–1000, a fixed 448² input. ms-swift trains it (LLaMA-Factory has no
    template); the workbench only writes data for it, so it has no transformers class and no tiny model."""

    name = box_format = "qwen-vl"
    hub_model = "Qwen/Qwen-VL-Chat"
    lf_template: str | None = None  # LLaMA-Factory 0.9.5 has no Qwen-VL (v1) template
    swift_template = "qwen_vl"
    lf_options: tuple[str, ...] = ()
    model_class: str | None = None
    model_types: tuple[str, ...] = ()
    vision = projector = language = ""
    patch_multiple = 14
    native_resolution = False  # its processor resizes to 448² whatever the file
    has_pixel_bounds = False
    boxes_in_resized_pixels = False
    image_wrap_tokens = 0
    image_placeholder = "<img>{path}</img>"  # ms-swift's qwen_vl template: the image's path between the tags
    turn_end = "<|im_end|>"
    assistant_header = "<|im_start|>assistant\n"
    generation: dict = {"do_sample": False}  # greedy: evaluation scores one deterministic answer
    box_pattern = _PAIR_RE

    # ----------------------------------------------------------------------------------- box text
    def format_box(self, xyxy: Sequence[float], size: tuple[int, int], **_: Any) -> str:
        x1, y1, x2, y2 = normalize_1000(xyxy, size)
        return f"({x1},{y1}),({x2},{y2})"

    def format_point(self, xy: Sequence[float], size: tuple[int, int], **_: Any) -> str:
        x, y = xy
        nx, ny, _, _ = normalize_1000((x, y, x, y), size)
        return f"({nx},{ny})"

    def unformat_box(self, coords: Sequence[float], size: tuple[int, int], **_: Any) -> list[float]:
        return from_1000(coords, size)

    def box_description(self, min_pixels: int, max_pixels: int) -> str:
        return "`(x1,y1),(x2,y2)` on 0–1000"

    # ----------------------------------------------------------------------------------- geometry
    def written_size(self, width: int, height: int, image_size: int, min_pixels: int,
                     max_pixels: int) -> tuple[int, int]:
        """Longest side ``image_size``, the source's aspect ratio to the pixel: the processor resizes every
        image to 448² anyway, so no rounding would reach the model."""
        return aspect_kept_size(width, height, image_size)

    def geometry_description(self, image_size: int, min_pixels: int, max_pixels: int,
                             written: set[tuple[int, int]]) -> str:
        text = f"longest side {image_size} px rounded to the model family's patch multiple, aspect ratio kept"
        if all(w % self.patch_multiple == 0 and h % self.patch_multiple == 0 for w, h in written):
            return text
        return (f"longest side {image_size} px, aspect ratio kept to the pixel (sides not rounded: the Qwen-VL processor "
                "resizes every image to 448×448)")

    def image_tokens(self, size: tuple[int, int], *, min_pixels: int, max_pixels: int, max_tiles: int) -> int:
        return 256 + 2

    # ----------------------------------------------------------------------------------- processor / model
    def processor_kwargs(self, crop_to_patches: bool, max_patches: int) -> dict:
        return {}

    def set_pixel_bounds(self, processor: Any, min_pixels: int, max_pixels: int) -> None:
        raise ConfigError(f"{self.name}: the processor has no pixel bounds")

    def pixel_bounds(self, processor: Any) -> tuple[int, int] | None:
        return None

    def build_tiny(self, out_dir: str | Path, make_tokenizer: Callable[..., Any], seed: int = 0,
                   min_pixels: int = 56 * 56, max_pixels: int = 224 * 224,
                   init_std: float | None = None) -> tuple[Any, Any]:
        raise ConfigError(f"{self.name}: no transformers class, so no tiny test model")


class Qwen2VL(QwenVL):
    """Qwen2-VL: Qwen-VL's box text, native-resolution images (module docstring)."""

    name = box_format = "qwen2-vl"
    hub_model = "Qwen/Qwen2-VL-2B-Instruct"
    lf_template = "qwen2_vl"
    swift_template = "qwen2_vl"
    model_class = "Qwen2VLForConditionalGeneration"
    model_types = ("qwen2_vl",)
    vision, projector, language = "model.visual", "model.visual.merger", "model.language_model"
    patch_multiple = QWEN_FACTOR
    native_resolution = True
    has_pixel_bounds = True
    image_placeholder = "<|vision_start|><|image_pad|><|vision_end|>"

    def written_size(self, width: int, height: int, image_size: int, min_pixels: int,
                     max_pixels: int) -> tuple[int, int]:
        """The aspect-kept size with longest side ``image_size``, then the processor's own resize, repeated until
        it changes nothing (one pass suffices except at extreme aspect ratios): the file is what it feeds."""
        s = image_size / max(width, height)
        size = resized_size((max(1, round(width * s)), max(1, round(height * s))), min_pixels, max_pixels)
        for _ in range(8):
            again = resized_size(size, min_pixels, max_pixels)
            if again == size:
                break
            size = again
        return size

    def geometry_description(self, image_size: int, min_pixels: int, max_pixels: int,
                             written: set[tuple[int, int]]) -> str:
        text = f"longest side {image_size} px rounded to the model family's patch multiple, aspect ratio kept"
        # The pixel bounds can move a side past the nearest multiple (an image under min_pixels is enlarged,
        # one over max_pixels shrunk): then the card names the sizes written.
        if any(max(w, h) != image_size for w, h in written):
            sizes = ", ".join(f"{w}×{h}" for w, h in sorted(written)[:6]) + (" …" if len(written) > 6 else "")
            text += (f", then the processor's bounds (min_pixels {min_pixels}, max_pixels {max_pixels}): written at "
                     f"{sizes}, the size the processor feeds")
        return text

    def image_tokens(self, size: tuple[int, int], *, min_pixels: int, max_pixels: int, max_tiles: int) -> int:
        return qwen_image_tokens(size[1], size[0], min_pixels, max_pixels) + 2

    def set_pixel_bounds(self, processor: Any, min_pixels: int, max_pixels: int) -> None:
        processor.image_processor.size = {"shortest_edge": int(min_pixels), "longest_edge": int(max_pixels)}

    def pixel_bounds(self, processor: Any) -> tuple[int, int] | None:
        size = processor.image_processor.size
        return int(size["shortest_edge"]), int(size["longest_edge"])

    # ----------------------------------------------------------------------------------- tiny test model
    def _tiny_processor(self, tok: Any, size: dict) -> Any:
        from transformers import Qwen2VLImageProcessor, Qwen2VLProcessor, Qwen2VLVideoProcessor

        kw = {"size": size, "patch_size": 14, "merge_size": 2, "temporal_patch_size": 2}
        return Qwen2VLProcessor(image_processor=Qwen2VLImageProcessor(**kw), video_processor=Qwen2VLVideoProcessor(**kw),
                                tokenizer=tok, chat_template=TINY_CHAT_TEMPLATE)

    def _tiny_model(self, tok: Any, init_std: float | None) -> Any:
        from transformers import Qwen2VLConfig, Qwen2VLForConditionalGeneration

        text = {"vocab_size": len(tok), **_TINY_TEXT, **_text_ids(tok, init_std)}
        vision = {"depth": 2, "embed_dim": 32, "hidden_size": 64, "mlp_ratio": 2, "num_heads": 2, "patch_size": 14,
                  "spatial_merge_size": 2, "temporal_patch_size": 2}
        return Qwen2VLForConditionalGeneration(Qwen2VLConfig(text_config=text, vision_config=vision, **_vision_ids(tok)))

    def build_tiny(self, out_dir: str | Path, make_tokenizer: Callable[..., Any], seed: int = 0,
                   min_pixels: int = 56 * 56, max_pixels: int = 224 * 224,
                   init_std: float | None = None) -> tuple[Any, Any]:
        """Save and reload the family's tiny random model and processor under ``out_dir``; returns (model,
        processor). ``make_tokenizer(dir, special_tokens=, chat_template=, named_tokens=)`` trains the tiny
        tokenizer (``workbench.testing.tiny_models.build_tiny_tokenizer``: the testing layer owns the corpus)."""
        import torch
        import transformers
        from transformers import AutoProcessor

        out = Path(out_dir)
        tok = make_tokenizer(out / "_tokenizer", special_tokens=TINY_SPECIAL_TOKENS, chat_template=TINY_CHAT_TEMPLATE,
                             named_tokens=None)
        self._tiny_processor(tok, {"shortest_edge": min_pixels, "longest_edge": max_pixels}).save_pretrained(out)
        proc = AutoProcessor.from_pretrained(out)
        torch.manual_seed(seed)
        self._tiny_model(proc.tokenizer, init_std).save_pretrained(out)
        return getattr(transformers, self.model_class).from_pretrained(out), proc


class Qwen25VL(Qwen2VL):
    """Qwen2.5-VL: Qwen2-VL's geometry, boxes in absolute pixels of the resized image (module docstring)."""

    name = box_format = "qwen2.5-vl"
    hub_model = "Qwen/Qwen2.5-VL-3B-Instruct"
    swift_template = "qwen2_5_vl"
    model_class = "Qwen2_5_VLForConditionalGeneration"
    model_types = ("qwen2_5_vl",)
    boxes_in_resized_pixels = True
    box_pattern = re.compile(rf"\s*\[{_NUM},{_NUM},{_NUM},{_NUM}\]\s*")

    def format_box(self, xyxy: Sequence[float], size: tuple[int, int], *, fed_size: tuple[int, int] | None = None,
                   min_pixels: int = QWEN_DEFAULT_MIN_PIXELS, max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> str:
        x1, y1, x2, y2 = qwen25_pixels(xyxy, size, fed_size, min_pixels, max_pixels)
        return f"[{x1}, {y1}, {x2}, {y2}]"

    def format_point(self, xy: Sequence[float], size: tuple[int, int], *, fed_size: tuple[int, int] | None = None,
                     min_pixels: int = QWEN_DEFAULT_MIN_PIXELS, max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> str:
        x, y = xy
        px, py, _, _ = qwen25_pixels((x, y, x, y), size, fed_size, min_pixels, max_pixels)
        return f"[{px}, {py}]"

    def unformat_box(self, coords: Sequence[float], size: tuple[int, int], *,
                     fed_size: tuple[int, int] | None = None, min_pixels: int = QWEN_DEFAULT_MIN_PIXELS,
                     max_pixels: int = QWEN_DEFAULT_MAX_PIXELS) -> list[float]:
        rw, rh = resized_size(fed_size or size, min_pixels, max_pixels)
        sx, sy = size[0] / rw, size[1] / rh
        x1, y1, x2, y2 = coords
        return [x1 * sx, y1 * sy, x2 * sx, y2 * sy]

    def box_description(self, min_pixels: int, max_pixels: int) -> str:
        return ("`[x1, y1, x2, y2]` absolute pixels on the image as the Qwen2.5-VL processor resizes it "
                f"(min_pixels {min_pixels}, max_pixels {max_pixels})")

    def _tiny_processor(self, tok: Any, size: dict) -> Any:
        from transformers import Qwen2_5_VLProcessor, Qwen2VLImageProcessor, Qwen2VLVideoProcessor

        kw = {"size": size, "patch_size": 14, "merge_size": 2, "temporal_patch_size": 2}
        return Qwen2_5_VLProcessor(image_processor=Qwen2VLImageProcessor(**kw), tokenizer=tok,
                                   video_processor=Qwen2VLVideoProcessor(**kw), chat_template=TINY_CHAT_TEMPLATE)

    def _tiny_model(self, tok: Any, init_std: float | None) -> Any:
        from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

        text = {"vocab_size": len(tok), **_TINY_TEXT, **_text_ids(tok, init_std)}
        vision = {"depth": 2, "hidden_size": 32, "intermediate_size": 64, "num_heads": 2, "out_hidden_size": 64,
                  "fullatt_block_indexes": [1], "patch_size": 14, "spatial_merge_size": 2, "temporal_patch_size": 2,
                  "window_size": 56}
        return Qwen2_5_VLForConditionalGeneration(Qwen2_5_VLConfig(text_config=text, vision_config=vision,
                                                                   **_vision_ids(tok)))


QWEN_VL, QWEN2_VL, QWEN2_5_VL = QwenVL(), Qwen2VL(), Qwen25VL()
