"""Greedy answers of a VLM for instruction-data prompts (``workbench eval vlm`` without ``--predictions``).

Loading: through the training side's one loader, :func:`workbench.train.vlm.load_trained` (a ``vlm`` run,
its ``model/``, an export, or a plain checkpoint of a family; a LoRA adapter merged onto its local base), so
evaluation sees the model exactly as training and export do. Before any weights load, the model's box format
(``workbench_model.json`` / ``workbench_export.json``, else its family's) must be the dataset's.

Model input: :func:`workbench.train.vlm_data.encode`, the function the training collator uses — the row's
messages up to the scored assistant turn through the processor's chat template with the generation prompt,
left-padded, with the **processor settings the model was trained with** (``processor_kwargs``: InternVL's
``crop_to_patches`` / ``max_patches``, which its processor would otherwise override at call time).

Qwen2/2.5-VL resize bounds (``processor_pixels``): ``auto`` (default) keeps the trained bounds the model's
folder records (its saved processor has them) — for ``qwen2.5-vl``, whose boxes are pixels of the image as
resized with the build's bounds, they must be the dataset's, else it is an error before weights load — and
uses the build's bounds for a checkpoint the workbench did not train; ``dataset`` forces the build's;
``model`` keeps the processor's own.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from workbench.errors import ConfigError
from workbench.models.vlm import get_family
from workbench.train.vlm import load_trained, model_info
from workbench.train.vlm_data import encode

log = logging.getLogger(__name__)


def resize_bounds(mode: str, info: dict, box_format: str, data_pixels: tuple[int, int],
                  manifest: str) -> tuple[int, int] | None:
    """The (min, max) pixels generation feeds a processor with pixel bounds (Qwen2/2.5-VL; None: the
    processor's own, or a family without bounds); checks that boxes in resized pixels (``qwen2.5-vl``) stay in
    the frame they are parsed in (module docstring)."""
    if not get_family(info["family"]).has_pixel_bounds:
        return None
    resized = get_family(box_format).boxes_in_resized_pixels
    trained = (info["min_pixels"], info["max_pixels"]) if "min_pixels" in info and "max_pixels" in info else None
    trained = tuple(int(v) for v in trained) if trained else None
    if mode == "auto":
        if trained and resized and trained != data_pixels:
            raise ConfigError(f"{info['path']}: trained with min_pixels/max_pixels {trained}, but {manifest} was "
                              f"built with {data_pixels}; {box_format} boxes are pixels of the resized image, so the "
                              "model would answer in another frame (rebuild the set, or processor_pixels=dataset)")
        return trained or data_pixels
    if mode == "dataset":
        if trained and trained != data_pixels:
            log.warning("processor_pixels=dataset: the model was trained at %s, fed %s", trained, data_pixels)
        return data_pixels
    if resized:
        log.warning("processor_pixels=model: the model's resize may differ from the build's %s; %s "
                    "boxes are pixels of the build's resize", data_pixels, box_format)
    return None


class VLMGenerator:
    """Greedy answers of a VLM for instruct-row prompts, timed per batch; counts the image tokens fed."""

    def __init__(self, model: Any, processor: Any, proc_kwargs: dict, max_new_tokens: int, device: str = "cpu",
                 generation: dict | None = None):
        self.model, self.proc, self.kw, self.max_new, self.device = model, processor, proc_kwargs, max_new_tokens, device
        self.generation = dict(generation or {"do_sample": False})  # the family's generate() settings: greedy
        tok = processor.tokenizer
        # Stop on the tokenizer's eos (the chat template's end of turn) and on every id the model's generation
        # config names (Qwen: <|im_end|> and <|endoftext|>), those inside the vocabulary.
        gc = getattr(model, "generation_config", None)
        ids = getattr(gc, "eos_token_id", None)
        ids = [ids] if isinstance(ids, int) else list(ids or [])
        self.eos = [i for i in dict.fromkeys([tok.eos_token_id, *ids]) if i is not None and 0 <= i < len(tok)]
        self.pad = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id
        self.image_token = getattr(processor, "image_token_id", None)
        self.image_tokens = 0

    def __call__(self, prompts: list[dict]) -> tuple[list[str], float]:
        """(answers, seconds of ``generate``) for one batch of rows whose messages end before the answer."""
        import torch

        enc = encode(self.proc, prompts, self.kw, generation=True, padding_side="left").to(self.device)
        if self.image_token is not None:
            self.image_tokens += int((enc["input_ids"] == self.image_token).sum())
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = self.model.generate(**enc, max_new_tokens=self.max_new, eos_token_id=self.eos, pad_token_id=self.pad,
                                      **self.generation)
        seconds = time.perf_counter() - t0
        gen = out[:, enc["input_ids"].shape[1]:]
        return self.proc.batch_decode(gen, skip_special_tokens=True), seconds


def generate_answers(cfg: Any, items: list, box_format: str, min_pixels: int, max_pixels: int,
                     manifest: str = "manifest.json") -> tuple[list[str], dict]:
    """(answers, info for results.json: ``model``, ``family``, ``latency_s_per_sample``, ``batch_size``,
    ``generate_s``, ``processor_pixels``, ``processor_kwargs``, ``image_tokens_per_item``) of every item."""
    import torch

    if not cfg.model:
        raise ConfigError("model: name a run folder or model folder (or pass --predictions FILE)")
    _, info = model_info(cfg.model)  # every check below comes before the weights load
    if info["box_format"] != box_format:
        raise ConfigError(f"{info['path']}: the model writes box_format {info['box_format']!r} "
                          f"({info['family']}), but {manifest} has {box_format!r}; evaluate on a set built with "
                          f"box_format={info['box_format']}")
    pixels = resize_bounds(cfg.processor_pixels, info, box_format, (min_pixels, max_pixels), manifest)
    before = torch.get_num_threads()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    try:
        model, proc, info = load_trained(cfg.model, cfg.device)
        fam = get_family(info["family"])
        if pixels:
            fam.set_pixel_bounds(proc, *pixels)
        gen = VLMGenerator(model, proc, info["processor_kwargs"], cfg.max_new_tokens, cfg.device, fam.generation)
        answers: list[str] = []
        total_s = 0.0
        for s in range(0, len(items), cfg.batch_size):
            chunk = items[s:s + cfg.batch_size]
            texts, sec = gen([{**it.row, "messages": it.prompt} for it in chunk])
            answers += texts
            total_s += sec
            log.info("generated %d/%d", len(answers), len(items))
    finally:
        torch.set_num_threads(before)
    n = len(items)
    return answers, {"model": info["path"], "family": info["family"], "latency_s_per_sample": total_s / n if n else None,
                     "batch_size": cfg.batch_size, "generate_s": total_s,
                     "processor_pixels": list(pixels) if pixels else None, "processor_kwargs": info["processor_kwargs"],
                     "image_tokens_per_item": gen.image_tokens / n if n else None}
