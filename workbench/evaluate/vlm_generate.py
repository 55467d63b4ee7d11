"""Greedy answers of a VLM for instruction-data prompts (``workbench eval vlm`` without ``--predictions``).

Loading: :func:`workbench.train.llm.resolve_model_dir` finds the model folder of a run (``RUN/model``, else its
latest checkpoint) or takes a model / export folder as is; ``AutoProcessor`` + ``AutoModelForImageTextToText``
load it without remote code; a LoRA adapter folder is loaded onto its base (``base_model_name_or_path``, a
local path) and merged in memory.

Prompts: the row's messages up to the scored assistant turn, each ``<image>`` placeholder an image part
(``instruct_rows.to_hf_messages``, absolute paths), through the processor's chat template with the generation
prompt; batches are left-padded. For Qwen2-VL / Qwen2.5-VL processors the resize bounds are set to the
build's ``min_pixels`` / ``max_pixels`` (``processor_pixels=dataset``): the ``qwen2.5-vl`` box coordinates are
pixels of the image as resized with those bounds, so the model must see the same resize.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from workbench.errors import ConfigError

log = logging.getLogger(__name__)


def load_vlm(ref: str, device: str = "cpu") -> tuple[Any, Any, dict]:
    """(model in eval mode, processor, info) of a run, model, export or adapter folder."""
    import torch
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from workbench.train.llm import MODEL_INFO, resolve_model_dir

    path = resolve_model_dir(ref)
    info_file = path / MODEL_INFO
    info = json.loads(info_file.read_text()) if info_file.exists() else {}
    dtype = torch.float32 if device == "cpu" else "auto"  # CPU kernels are fastest (and exact) in float32
    adapter = path / "adapter_config.json"
    if adapter.exists():
        from peft import PeftModel

        base = json.loads(adapter.read_text()).get("base_model_name_or_path")
        if not base or not Path(base).is_dir():
            raise ConfigError(f"{adapter}: base_model_name_or_path {base!r} is not a local folder (nothing is "
                              "downloaded); export a merged model or fix the path")
        model = AutoModelForImageTextToText.from_pretrained(base, local_files_only=True, dtype=dtype)
        model = PeftModel.from_pretrained(model, path, local_files_only=True).merge_and_unload()
        has_proc = any((path / f).exists() for f in ("preprocessor_config.json", "processor_config.json"))
        proc_dir = path if has_proc else Path(base)
    else:
        model = AutoModelForImageTextToText.from_pretrained(path, local_files_only=True, dtype=dtype)
        proc_dir = path
    processor = AutoProcessor.from_pretrained(proc_dir, local_files_only=True)
    return model.to(device).eval(), processor, {**info, "path": str(path)}


def set_pixel_bounds(processor: Any, min_pixels: int, max_pixels: int) -> bool:
    """Give a Qwen2-VL-style image processor (``size`` with ``shortest_edge``/``longest_edge`` in pixels) the
    build's bounds; False for processors without them (InternVL tiles: boxes are on 0–1000 there)."""
    ip = getattr(processor, "image_processor", None)
    size = getattr(ip, "size", None)
    if ip is None or size is None or "longest_edge" not in size or not hasattr(ip, "merge_size"):
        return False
    ip.size = {"shortest_edge": int(min_pixels), "longest_edge": int(max_pixels)}
    for name, v in (("min_pixels", min_pixels), ("max_pixels", max_pixels)):
        if hasattr(ip, name):
            setattr(ip, name, int(v))
    return True


class VLMGenerator:
    """Greedy answers of a VLM for chat conversations with image parts, timed per batch."""

    def __init__(self, model: Any, processor: Any, max_new_tokens: int, device: str = "cpu"):
        self.model, self.proc, self.max_new, self.device = model, processor, max_new_tokens, device
        tok = processor.tokenizer
        tok.padding_side = "left"  # generation continues every row from its own last token
        # Stop on the tokenizer's eos (the chat template's end of turn) and on every id the model's generation
        # config names (Qwen: <|im_end|> and <|endoftext|>), those inside the vocabulary.
        gc = getattr(model, "generation_config", None)
        ids = getattr(gc, "eos_token_id", None)
        ids = [ids] if isinstance(ids, int) else list(ids or [])
        self.eos = [i for i in dict.fromkeys([tok.eos_token_id, *ids]) if i is not None and 0 <= i < len(tok)]
        self.pad = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id

    def __call__(self, conversations: list[list[dict]]) -> tuple[list[str], float]:
        """(answers, seconds of ``generate``) for one batch."""
        import torch

        enc = self.proc.apply_chat_template(conversations, add_generation_prompt=True, tokenize=True,
                                            return_dict=True, return_tensors="pt",
                                            processor_kwargs={"padding": True})
        enc = enc.to(self.device)
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = self.model.generate(**enc, max_new_tokens=self.max_new, do_sample=False, eos_token_id=self.eos,
                                      pad_token_id=self.pad)
        seconds = time.perf_counter() - t0
        gen = out[:, enc["input_ids"].shape[1]:]
        return self.proc.batch_decode(gen, skip_special_tokens=True), seconds


def generate_answers(cfg: Any, items: list, box_format: str, min_pixels: int,
                     max_pixels: int) -> tuple[list[str], dict]:
    """(answers, info for results.json: ``model``, ``latency_s_per_sample``, ``batch_size``, ``generate_s``,
    ``processor_pixels``) of every item."""
    import torch

    from workbench.builders.instruct_rows import to_hf_messages

    if not cfg.model:
        raise ConfigError("model: name a run folder or model folder (or pass --predictions FILE)")
    before = torch.get_num_threads()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    try:
        model, proc, info = load_vlm(cfg.model, cfg.device)
        pixels = None
        if cfg.processor_pixels == "dataset" and set_pixel_bounds(proc, min_pixels, max_pixels):
            pixels = [min_pixels, max_pixels]
        elif box_format == "qwen2.5-vl":
            log.warning("processor_pixels=model: the model's resize may differ from the build's (%d..%d px); "
                        "qwen2.5-vl boxes are pixels of the build's resize", min_pixels, max_pixels)
        gen = VLMGenerator(model, proc, cfg.max_new_tokens, cfg.device)
        answers: list[str] = []
        total_s = 0.0
        for s in range(0, len(items), cfg.batch_size):
            chunk = items[s:s + cfg.batch_size]
            # to_hf_messages resolves paths against a root; the loader already made them absolute.
            convs = [to_hf_messages({**it.row, "messages": it.prompt}, "/") for it in chunk]
            texts, sec = gen(convs)
            answers += texts
            total_s += sec
            log.info("generated %d/%d", len(answers), len(items))
    finally:
        torch.set_num_threads(before)
    return answers, {"model": info.get("path"), "latency_s_per_sample": total_s / len(items) if items else None,
                     "batch_size": cfg.batch_size, "generate_s": total_s, "processor_pixels": pixels}
