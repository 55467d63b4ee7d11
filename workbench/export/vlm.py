"""``workbench export model RUN [--merge]`` for a ``vlm`` run: a folder that loads with the family's
transformers class (``Qwen2_5_VLForConditionalGeneration`` / ``Qwen2VLForConditionalGeneration`` /
``InternVLForConditionalGeneration``) ``.from_pretrained(DIR)`` and ``AutoProcessor.from_pretrained(DIR)``.

Contents: weights in safetensors (LoRA merged into the base with ``--merge``, a trained projector included;
else the adapter alone, its base's local path in ``adapter_config.json``); the processor (tokenizer, chat
template, image processor with the pixel bounds trained with); ``generation_config.json`` (greedy, stops at
the end-of-turn token); ``workbench_export.json`` with the family, the **box format** its grounding text is in
(``workbench eval vlm`` parses it back), the processor settings, the source run and the smoke check.

The smoke check reloads the folder, feeds an image prompt (the first sample of ``--smoke-data
INSTRUCT_DIR[:split]``, else a built-in synthetic frame), compares the next-token logits with the in-memory
source model and generates; a load failure, non-finite or mismatching logits, or a failing generation raise
:class:`~workbench.export.model.ExportError`.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from workbench.data import load_dataset_dir, parse_data_ref
from workbench.export.check import ExportError, compare_and_generate, generation_config
from workbench.models.vlm import VLMFamily
from workbench.train import vlm_data
from workbench.train.vlm import load_trained

ADAPTER_FILES = ("adapter_config.json", "adapter_model.safetensors")
SMOKE_PROMPT = "CAM_FRONT: <image>\nIdentify the critical objects of the scene and why they matter."


def _error(msg: str) -> Exception:
    return ExportError(msg)


def smoke_sample(smoke_data: str | None, tmp: Path) -> dict:
    """A row in the instruct format: the first of ``smoke_data`` (DIR[:split]), else one synthetic frame."""
    if smoke_data:
        d, split = parse_data_ref(smoke_data, "val")
        return next(iter(load_dataset_dir(d).rows(split)))
    from PIL import Image

    h, w = 252, 448
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = (150, 170, 200)
    img[h // 2:] = (110, 110, 110)
    img[120:170, 190:260] = (200, 30, 30)  # a car ahead
    path = tmp / "smoke.png"
    Image.fromarray(img).save(path)
    return {"id": "smoke", "images": [str(path)],
            "messages": [{"role": "user", "content": SMOKE_PROMPT}, {"role": "assistant", "content": ""}]}


def _inputs(processor: Any, row: dict, proc_kwargs: dict) -> Any:
    return vlm_data.encode(processor, [{**row, "messages": row["messages"][:-1]}], proc_kwargs, generation=True)


def smoke_check(out: Path, reference: Any, fam: VLMFamily, row: dict, proc_kwargs: dict,
                max_new_tokens: int, atol: float) -> dict:
    """Reload ``out``, compare with ``reference`` on ``row``'s prompt and generate (module docstring)."""
    from transformers import AutoProcessor, GenerationConfig

    try:
        proc = AutoProcessor.from_pretrained(out, local_files_only=True)
        model = vlm_data.model_class(fam).from_pretrained(out, local_files_only=True, dtype="auto").eval()
        gen = GenerationConfig.from_pretrained(out)
    except Exception as e:  # any load failure means a broken export
        raise _error(f"{out}: the export does not load with from_pretrained: {type(e).__name__}: {e}") from e
    if not proc.chat_template:
        raise _error(f"{out}: the exported processor has no chat template")
    enc = _inputs(proc, row, proc_kwargs)
    diff, new = compare_and_generate(out, model, reference, enc, atol, generation_config=gen)
    eos = gen.eos_token_id if isinstance(gen.eos_token_id, list) else [gen.eos_token_id]
    text = proc.tokenizer.decode(new, skip_special_tokens=True)
    return {"max_logit_diff": diff, "generated_tokens": int(len(new)), "answer": text,
            "stopped": bool(len(new) and int(new[-1]) in eos), "image_tokens": int(
                sum(int((enc["input_ids"][0] == i).sum()) for i in {getattr(proc, "image_token_id", None)} - {None})),
            "has_box": "<box>" in text, "prompt_id": str(row.get("id"))}


def export_vlm(src: Path, out: Path, info: dict, merge: bool, smoke_data: str | None, max_new_tokens: int,
               atol: float | None) -> dict:
    """Write the VLM export of model folder ``src`` (with its ``workbench_model.json`` ``info``) to ``out``."""
    fam = vlm_data.family(info["family"])
    # the trained model as it is in memory (base + adapter unmerged, or the full weights), in its saved dtype
    model, proc, _ = load_trained(src, device="cpu", merge=False, dtype="auto")
    is_adapter = (src / "adapter_config.json").exists()
    if is_adapter and merge:
        model = model.merge_and_unload()
    if is_adapter and not merge:
        for name in ADAPTER_FILES:
            shutil.copy2(src / name, out / name)
    else:
        model.save_pretrained(out, safe_serialization=True)
    proc.save_pretrained(out)
    tok = proc.tokenizer
    gen = generation_config(model, tok, max_new_tokens)
    gen.eos_token_id = tok.convert_tokens_to_ids(info.get("turn_end") or fam.turn_end)
    gen.save_pretrained(out)
    dtype = next(model.parameters()).dtype
    tol = atol if atol is not None else (1e-4 if dtype == torch.float32 else 5e-2)
    kw = dict(info.get("processor_kwargs") or {})
    smoke = smoke_check(out, model, fam, smoke_sample(smoke_data, out), kw, max_new_tokens, tol)
    (out / "smoke.png").unlink(missing_ok=True)
    return {"recipe": "vlm", "family": info["family"], "box_format": info.get("box_format", fam.box_format),
            "model_class": fam.model_class, "source": str(src), "merged": not is_adapter or merge,
            "adapter_only": is_adapter and not merge, "base_model": info.get("base_model"),
            "dtype": str(dtype).removeprefix("torch."), "processor_kwargs": kw,
            **{k: info[k] for k in ("min_pixels", "max_pixels") if k in info}, "smoke": smoke}
