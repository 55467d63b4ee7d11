"""``workbench export model RUN [--merge] --out DIR``: the fast-system LLM as a folder that loads with plain
``AutoModelForCausalLM.from_pretrained(DIR)`` / ``AutoTokenizer.from_pretrained(DIR)``; a ``vlm`` run (its
``workbench_model.json`` says so) goes to :mod:`workbench.export.vlm` (weights, processor, box format).

Contents: weights in safetensors — merged into the base with ``--merge`` (or a full fine-tune's own), else the
LoRA adapter alone with its base's local path in ``adapter_config.json`` (transformers loads it through PEFT);
the tokenizer with its chat template; ``generation_config.json`` (greedy, stops at ``<|im_end|>``);
``workbench_export.json`` with the prompt version the model was trained on, the source run and the smoke check.
(An adapter folder loaded through ``from_pretrained`` takes its base's generation config; pass
``GenerationConfig.from_pretrained(DIR)`` to ``generate`` to use the exported one.)

The smoke check reloads the folder from disk, compares its next-token logits on a sample prompt with the
in-memory source model (a broken merge or a wrong file shows here), generates an answer and parses it with
the shared parser. A failed load, non-finite or mismatching logits or a failing generation raise
:class:`ExportError`; an unparseable answer is reported, and raises too with ``require_parse``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch

from workbench.agent.prompts import (
    PROMPT_VERSION,
    SYSTEM_PROMPT,
    parse_answer,
    prompt_messages,
    render_prompt,
    user_prompt,
)
from workbench.data import parse_data_ref
from workbench.errors import ConfigError
from workbench.export.check import EXPORT_INFO, ExportError, compare_and_generate, generation_config
from workbench.export.vlm import export_vlm
from workbench.fileio import write_json_atomic
from workbench.train import sft_data
from workbench.train.llm import MODEL_INFO, resolve_model_dir

ADAPTER_FILES = ("adapter_config.json", "adapter_model.safetensors")


class _Shot:
    description = "The ego vehicle is following the lane at 10.0 m/s. There are no critical objects; the way ahead is clear."
    ego_text = "Your current speed is 10.0 m/s, acceleration 0.0 m/s², navigation: follow the lane."
    reasoning = ""
    decision = None


def sample_messages(smoke_data: str | None) -> list[dict]:
    """The smoke check's prompt: the first example of ``smoke_data`` (SFT DIR[:split]), else a built-in scene."""
    if smoke_data:
        d, split = parse_data_ref(smoke_data, "val")
        return prompt_messages(sft_data.load_sft_rows(d, split, 1)[0])
    return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": user_prompt(_Shot(), [])}]


def _load_source(path: Path) -> Any:
    from transformers import AutoModelForCausalLM

    try:
        if (path / "adapter_config.json").exists():
            from peft import AutoPeftModelForCausalLM

            return AutoPeftModelForCausalLM.from_pretrained(path, local_files_only=True, dtype="auto")
        return AutoModelForCausalLM.from_pretrained(path, local_files_only=True, dtype="auto")
    except Exception as e:  # a truncated safetensors file, a missing shard, ...: a broken folder
        raise ExportError(f"{path}: the model does not load ({type(e).__name__}: {str(e)[:200]}); a save or copy "
                          "that did not finish? train again (the run resumes) or copy it again") from None


def _write_weights(src_dir: Path, model: Any, out: Path, merge: bool) -> tuple[Any, bool]:
    """Write the weights; returns (the in-memory reference model, merged?)."""
    is_adapter = (src_dir / "adapter_config.json").exists()
    if is_adapter and merge:
        model = model.merge_and_unload()
        model.save_pretrained(out, safe_serialization=True)
        return model, True
    if is_adapter:
        for name in ADAPTER_FILES:
            shutil.copy2(src_dir / name, out / name)
        return model, False
    model.save_pretrained(out, safe_serialization=True)
    return model, True


def smoke_check(out: Path, reference: Any, messages: list[dict], max_new_tokens: int, atol: float) -> dict:
    """Reload ``out`` and check it against ``reference`` (see the module docstring)."""
    from transformers import AutoModelForCausalLM, AutoTokenizer

    try:
        tok = AutoTokenizer.from_pretrained(out, local_files_only=True)
        model = AutoModelForCausalLM.from_pretrained(out, local_files_only=True, dtype="auto").eval()
    except Exception as e:  # any load failure means a broken export
        raise ExportError(f"{out}: the export does not load with from_pretrained: {type(e).__name__}: {e}") from e
    if not tok.chat_template:
        raise ExportError(f"{out}: the exported tokenizer has no chat template")
    enc = tok(render_prompt(tok, messages), return_tensors="pt", add_special_tokens=False)
    diff, ids = compare_and_generate(out, model, reference, enc, atol, max_new_tokens=max_new_tokens, do_sample=False)
    text = tok.decode(ids, skip_special_tokens=True)
    parsed = parse_answer(text)
    return {"max_logit_diff": diff, "generated_tokens": int(len(ids)), "answer": text, "parsed": parsed.ok,
            "decision": parsed.decision, "parse_error": parsed.error,
            "stopped": bool(len(ids) and int(ids[-1]) == tok.eos_token_id)}


def export_model(run: str, out_dir: str, merge: bool = False, *, overwrite: bool = False,
                 smoke_data: str | None = None, require_parse: bool = False, max_new_tokens: int = 192,
                 atol: float | None = None) -> dict:
    """Export the model of ``run`` (run folder or model folder) to ``out_dir``; returns the export info."""
    from transformers import AutoTokenizer

    src = resolve_model_dir(run)
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ConfigError(f"{out} is not empty; pass --overwrite to replace it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    info = json.loads((src / MODEL_INFO).read_text()) if (src / MODEL_INFO).exists() else {}
    if info.get("recipe") == "vlm":  # a VLM run: weights + processor + box format (workbench/export/vlm.py)

        export = export_vlm(src, out, info, merge, smoke_data, max_new_tokens, atol)
        write_json_atomic(out / EXPORT_INFO, export)
        return export
    tok = AutoTokenizer.from_pretrained(src, local_files_only=True)
    model, merged = _write_weights(src, _load_source(src), out, merge)
    if info:  # the training record (prompt layout, trained k) travels with the weights
        write_json_atomic(out / MODEL_INFO, info)
    tok.save_pretrained(out)
    generation_config(model, tok, max_new_tokens).save_pretrained(out)
    dtype = next(model.parameters()).dtype
    tol = atol if atol is not None else (1e-4 if dtype == torch.float32 else 5e-2)
    smoke = smoke_check(out, model, sample_messages(smoke_data), max_new_tokens, tol)
    export = {"prompt_version": info.get("prompt_version", PROMPT_VERSION), "source": str(src), "merged": merged,
              "adapter_only": not merged, "base_model": info.get("base_model"), "dtype": str(dtype).removeprefix("torch."),
              "recipe": info.get("recipe"), "prompt_layout": info.get("prompt_layout"), "k": info.get("k"),
              "k_values": info.get("k_values"), "k_zero_share": info.get("k_zero_share"), "smoke": smoke}
    write_json_atomic(out / EXPORT_INFO, export)
    if require_parse and not smoke["parsed"]:
        raise ExportError(f"{out}: the exported model's answer does not parse ({smoke['parse_error']}): "
                          f"{smoke['answer'][:200]!r}")
    return export
