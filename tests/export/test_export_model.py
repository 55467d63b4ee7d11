"""``workbench export model``: merged / adapter / full exports reload with plain from_pretrained and generate a
parseable answer; a broken export fails loudly."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from workbench.agent.prompts import PROMPT_VERSION, parse_answer, prompt_messages, render_prompt
from workbench.cli import main
from workbench.testing.tiny_sft import make_tiny_sft, train_tiny_fast_llm
from workbench.train import sft_data

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sft(tmp_path_factory) -> Path:
    return make_tiny_sft(tmp_path_factory.mktemp("mem"), k=1)


@pytest.fixture(scope="module")
def scratch_run(tmp_path_factory, sft) -> Path:
    """A tiny model trained from scratch (full fine-tune) until it answers in the format."""
    return train_tiny_fast_llm(tmp_path_factory.mktemp("runs") / "scratch", sft)


@pytest.fixture(scope="module")
def lora_run(tmp_path_factory, sft, scratch_run) -> Path:
    """LoRA on top of the trained tiny model (a stand-in for a pretrained chat checkpoint)."""
    out = tmp_path_factory.mktemp("runs") / "lora"
    rc = main(["train", str(REPO / "recipes" / "fast_llm_qwen25_0p5b_lora.yaml"), f"model.path={scratch_run / 'model'}",
               f"data.dataset={sft}", f"run.output_dir={out}", "train.bf16=false", "train.gradient_checkpointing=false",
               "model.dtype=float32", "run.device=cpu", "run.progress=false", "run.max_steps=3", "optim.lr=0.001",
               "lora.r=4", "lora.alpha=8", "data.eval_split="])
    assert rc == 0
    return out


def _generate(model_dir: Path, sft: Path) -> str:
    from transformers import AutoModelForCausalLM, AutoTokenizer, GenerationConfig

    tok = AutoTokenizer.from_pretrained(model_dir)
    model = AutoModelForCausalLM.from_pretrained(model_dir).eval()
    row = sft_data.load_sft_rows(sft, "val", 1)[0]
    enc = tok(render_prompt(tok, prompt_messages(row)), return_tensors="pt",
              add_special_tokens=False)
    # generation_config.json: greedy, stops at <|im_end|> (read explicitly: an adapter folder loads its base's)
    out = model.generate(**enc, generation_config=GenerationConfig.from_pretrained(model_dir))
    return tok.decode(out[0, enc["input_ids"].shape[1]:], skip_special_tokens=True)


def test_merged_lora_export_reloads_and_generates_a_parseable_answer(lora_run, sft, tmp_path):
    out = tmp_path / "merged"
    assert main(["export", "model", str(lora_run), "--merge", "--out", str(out), "--smoke-data", f"{sft}:val",
                 "--require-parse"]) == 0
    info = json.loads((out / "workbench_export.json").read_text())
    assert info["merged"] and info["prompt_version"] == PROMPT_VERSION and info["smoke"]["parsed"]
    assert info["smoke"]["max_logit_diff"] < 1e-4 and info["smoke"]["stopped"]
    assert (out / "model.safetensors").exists() and not (out / "adapter_config.json").exists()
    from safetensors import safe_open

    with safe_open(out / "model.safetensors", "pt") as fh:
        assert not [k for k in fh.keys() if "lora" in k]
    gen = json.loads((out / "generation_config.json").read_text())
    assert gen["do_sample"] is False and gen["eos_token_id"] is not None
    answer = _generate(out, sft)
    parsed = parse_answer(answer)
    assert parsed.ok, answer  # a tiny model taught the format on an overfit set; decisions are not checked here


def test_adapter_export_loads_through_from_pretrained(lora_run, sft, tmp_path):
    out = tmp_path / "adapter"
    assert main(["export", "model", str(lora_run), "--out", str(out), "--smoke-data", f"{sft}:val"]) == 0
    info = json.loads((out / "workbench_export.json").read_text())
    assert info["adapter_only"] and (out / "adapter_model.safetensors").exists()
    assert not (out / "model.safetensors").exists()
    assert info["smoke"]["max_logit_diff"] < 1e-4
    assert parse_answer(_generate(out, sft)).ok


def test_full_finetune_export(scratch_run, sft, tmp_path):
    out = tmp_path / "full"
    assert main(["export", "model", str(scratch_run), "--out", str(out), "--smoke-data", str(sft),
                 "--require-parse"]) == 0
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(out)
    assert tok.chat_template and tok.eos_token == "<|im_end|>"
    # not empty without --overwrite: refused with exit code 2
    assert main(["export", "model", str(scratch_run), "--out", str(out)]) == 2


def test_broken_export_fails_loudly(scratch_run, sft, tmp_path):
    from transformers import AutoModelForCausalLM

    from workbench.export.check import ExportError
    from workbench.export.model import export_model, sample_messages, smoke_check

    out = tmp_path / "ok"
    export_model(str(scratch_run), str(out), smoke_data=str(sft))
    other = AutoModelForCausalLM.from_pretrained(out)
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.05 * torch.randn_like(p))
    with pytest.raises(ExportError, match="logits differ"):
        smoke_check(out, other, sample_messages(str(sft)), 8, 1e-4)
    (out / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ExportError, match="does not load"):
        smoke_check(out, other, sample_messages(None), 8, 1e-4)


def test_a_half_written_model_is_refused_by_name(scratch_run, sft, tmp_path, capsys):
    # RUN/model is renamed into place whole; a model truncated later (a copy cut short) is a clear error.
    assert (scratch_run / "model" / "workbench_model.json").exists()
    assert not list(scratch_run.glob(".model.partial"))
    run = tmp_path / "run"
    shutil.copytree(scratch_run, run)
    weights = run / "model" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    assert main(["export", "model", str(run), "--out", str(tmp_path / "x")]) == 2
    assert "the model does not load" in capsys.readouterr().err
    assert main(["eval", "llm", "--model", str(run), "--data", f"{sft}:val", "--out", str(tmp_path / "e"),
                 "ablation=[]", "max_examples=2"]) == 2
    assert "the model does not load" in capsys.readouterr().err
