"""The fast-system LLM recipe: answer-only loss mask on token ids per chat-template family, the CPU recipe
through the real CLI (loss falls, run folder), exact resume, each LoRA recipe's family, a 2-process run."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from workbench.agent.prompts import PROMPT_VERSION
from workbench.cli import main
from workbench.config import load_yaml
from workbench.errors import ConfigError, LogError
from workbench.testing.tiny_sft import make_tiny_sft, seal, sft_texts
from workbench.train.harness import Run, load_recipe_config, read_metrics
from workbench.train.llm_scratch import family_chat_template, save_family_tiny_lm

REPO = Path(__file__).resolve().parents[2]
RECIPES = REPO / "recipes"
LORA_RECIPES = {"qwen1.5": "fast_llm_qwen15_1p8b_lora.yaml", "qwen2.5": "fast_llm_qwen25_0p5b_lora.yaml"}
# A tiny scratch model for the CPU recipe (the recipe's own sizes take minutes).
TINY_SCRATCH = ["model.scratch.vocab_size=600", "model.scratch.hidden_size=64", "model.scratch.intermediate_size=128",
                "model.scratch.num_hidden_layers=2", "model.scratch.num_attention_heads=4",
                "model.scratch.num_key_value_heads=2", "run.threads=1"]
# The GPU recipes, made runnable on CPU in seconds.
ON_CPU = ["train.bf16=false", "train.gradient_checkpointing=false", "model.dtype=float32", "run.device=cpu",
          "run.progress=false", "run.tensorboard=false", "run.threads=1"]


@pytest.fixture(scope="module")
def sft(tmp_path_factory) -> Path:
    return make_tiny_sft(tmp_path_factory.mktemp("mem"), k=1)


@pytest.fixture(scope="module")
def family_models(tmp_path_factory, sft) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("models")
    return {f: save_family_tiny_lm(root / f, sft_texts(sft), f) for f in ("qwen1.5", "qwen2.5", "chatml")}


@pytest.fixture(scope="module")
def rare_stop_sft(tmp_path_factory, sft) -> Path:
    """The tiny set with one STOP row, first, then the 36 others (12 each of AC, DC, IDLE, in turn)."""
    from workbench.train.sft_data import load_sft_rows, target_decisions

    out = tmp_path_factory.mktemp("rare") / "sft"
    out.mkdir()
    rows = load_sft_rows(sft, "train")
    decisions = target_decisions(rows, sft / "train.jsonl")
    stops = [r for r, d in zip(rows, decisions, strict=True) if d == "STOP"]
    keep = stops[:1] + [r for r, d in zip(rows, decisions, strict=True) if d != "STOP"]
    (out / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in keep))
    (out / "val.jsonl").write_text((sft / "val.jsonl").read_text())
    return seal(out)


def _lora_cfg(recipe: str, model_dir: Path, sft: Path, out: Path, extra: list[str] = ()):
    return load_recipe_config(RECIPES / recipe, [f"model.path={model_dir}", f"data.dataset={sft}",
                                                 f"run.output_dir={out}", *ON_CPU, *extra])


@pytest.mark.parametrize("family", ["qwen1.5", "qwen2.5", "chatml"])
def test_loss_mask_covers_the_answer_and_stop_token_only(family, family_models, sft, tmp_path):
    from workbench.train.llm import build_trainer

    _, cfg = _lora_cfg(LORA_RECIPES.get(family, "fast_llm_qwen25_1p5b_lora.yaml"), family_models[family], sft,
                       tmp_path / "run", ["data.max_examples=3"])
    trainer, _, counts = build_trainer(cfg, Run.open(cfg))
    tok = trainer.processing_class
    assert tok.chat_template == family_chat_template(family)
    rows = [json.loads(ln) for ln in (sft / "train.jsonl").read_text().splitlines()[:3]]
    for row, ex in zip(rows, trainer.train_dataset, strict=True):
        prompt = tok.apply_chat_template(row["messages"][:-1], tokenize=False, add_generation_prompt=True)
        prompt_ids = tok(prompt, add_special_tokens=False)["input_ids"]
        answer_ids = tok(row["messages"][-1]["content"], add_special_tokens=False)["input_ids"]
        assert ex["input_ids"] == prompt_ids + answer_ids + [tok.eos_token_id]
        assert ex["labels"] == [-100] * len(prompt_ids) + answer_ids + [tok.eos_token_id]
        assert tok.convert_ids_to_tokens(tok.eos_token_id) == "<|im_end|>"
    if family == "qwen1.5":  # why the recipe renders its own view: this template never closes the last turn
        full = tok.apply_chat_template(rows[0]["messages"], tokenize=False)
        assert not full.endswith("<|im_end|>\n") and full.endswith(rows[0]["messages"][-1]["content"])
    assert counts["dropped_overlong"] == 0 and counts["train_examples"] == 3


def test_train_on_prompt_puts_every_token_under_the_loss(family_models, sft, tmp_path):
    from workbench.train.llm import build_trainer

    _, cfg = _lora_cfg("fast_llm_qwen25_0p5b_lora.yaml", family_models["qwen2.5"], sft, tmp_path / "run",
                       ["data.max_examples=2", "data.train_on_prompt=true"])
    trainer, _, _ = build_trainer(cfg, Run.open(cfg))
    tok = trainer.processing_class
    rows = [json.loads(ln) for ln in (sft / "train.jsonl").read_text().splitlines()[:2]]
    for row, ex in zip(rows, trainer.train_dataset, strict=True):
        prompt = tok.apply_chat_template(row["messages"][:-1], tokenize=False, add_generation_prompt=True)
        n_prompt = len(tok(prompt, add_special_tokens=False)["input_ids"])
        assert n_prompt > 20 and ex["labels"] == ex["input_ids"]
        assert ex["input_ids"][-1] == tok.eos_token_id


def test_cpu_recipe_through_cli_loss_falls_and_run_folder(sft, tmp_path):
    out = tmp_path / "cpu"
    rc = main(["train", str(RECIPES / "fast_llm_cpu.yaml"), f"data.dataset={sft}", f"run.output_dir={out}",
               *TINY_SCRATCH, "data.max_examples=8", "optim.epochs=24", "optim.lr=0.005", "optim.warmup_steps=2",
               "run.log_every_steps=2", "run.checkpoint_every_steps=0", "run.progress=false"])
    assert rc == 0
    losses = [m["loss"] for m in read_metrics(out) if "loss" in m]
    assert len(losses) == 12  # 8 examples / batch 8 x 24 epochs, logged every 2 steps
    assert losses[-1] < 0.5 * losses[0] and max(losses[-3:]) < min(losses[:3]), losses
    summary = json.loads((out / "summary.json").read_text())
    assert summary["finished"] and summary["steps"] == 24 and summary["train_examples"] == 8
    _, saved = load_recipe_config(out / "config.yaml")
    assert load_yaml(out / "config.yaml") == yaml.safe_load((out / "config.yaml").read_text())
    assert saved.model.scratch.hidden_size == 64 and saved.optim.epochs == 24
    assert list((out / "tb").glob("events.*")), "tensorboard events missing"
    assert (out / "checkpoints" / "latest.txt").read_text().strip() == "checkpoint-24"
    from transformers import AutoModelForCausalLM, AutoTokenizer

    model = AutoModelForCausalLM.from_pretrained(out / "model")
    tok = AutoTokenizer.from_pretrained(out / "model")
    assert model.config.model_type == "qwen2" and tok.eos_token == "<|im_end|>" and tok.chat_template
    assert json.loads((out / "model" / "workbench_model.json").read_text())["prompt_version"] == PROMPT_VERSION


def test_balance_repeats_the_rare_decision_rows_in_the_trainer_dataset(family_models, rare_stop_sft, tmp_path):
    from workbench.train.llm import build_trainer

    _, cfg = _lora_cfg("fast_llm_qwen25_0p5b_lora.yaml", family_models["qwen2.5"], rare_stop_sft, tmp_path / "run",
                       ["data.balance=sqrt"])
    trainer, _, counts = build_trainer(cfg, Run.open(cfg))
    assert counts["balance_repeats"] == {"AC": 1, "DC": 1, "IDLE": 1, "STOP": 3}  # round(sqrt(12 / 1))
    assert counts["unique_train_examples"] == 37 and counts["train_examples"] == 39 == len(trainer.train_dataset)
    tok = trainer.processing_class
    stop_ids = tok("STOP", add_special_tokens=False)["input_ids"]
    assert sum(ex["input_ids"][-len(stop_ids) - 1:-1] == stop_ids for ex in trainer.train_dataset) == 3
    _, plain = _lora_cfg("fast_llm_qwen25_0p5b_lora.yaml", family_models["qwen2.5"], rare_stop_sft,
                         tmp_path / "plain")
    assert len(build_trainer(plain, Run.open(plain))[0].train_dataset) == 37


@pytest.mark.parametrize("sampling", ["random", "group_by_length", "mega_batches", "balanced"])
def test_resume_continues_the_same_loss_curve(sampling, family_models, sft, rare_stop_sft, tmp_path):
    data = rare_stop_sft if sampling == "balanced" else sft
    common = [f"model.path={family_models['qwen2.5']}", f"data.dataset={data}", *ON_CPU, "optim.lr=0.01",
              {"balanced": "train.sampling=random", "mega_batches": "train.sampling=group_by_length"}.get(
                  sampling, f"train.sampling={sampling}"),
              f"train.group_batches={2 if sampling == 'mega_batches' else 0}",
              f"data.balance={'sqrt' if sampling == 'balanced' else 'none'}",
              "optim.global_batch_size=4", "optim.per_device_batch_size=2", "optim.epochs=1",
              # balanced: the STOP row x round(sqrt(7)) = 3 + 21 others, so also 24 examples, 6 steps
              f"data.max_examples={22 if sampling == 'balanced' else 24}",
              "run.log_every_steps=1", "run.checkpoint_every_steps=2"]
    recipe = str(RECIPES / "fast_llm_qwen25_0p5b_lora.yaml")
    assert main(["train", recipe, *common, f"run.output_dir={tmp_path / 'full'}"]) == 0
    part = tmp_path / "part"
    assert main(["train", recipe, *common, f"run.output_dir={part}", "run.max_steps=3"]) == 0
    assert json.loads((part / "summary.json").read_text())["finished"] is False
    assert main(["train", recipe, *common, f"run.output_dir={part}"]) == 0
    full = [m["loss"] for m in read_metrics(tmp_path / "full") if "loss" in m]
    resumed = [m["loss"] for m in read_metrics(part) if "loss" in m]
    assert len(full) == 6 and [m["step"] for m in read_metrics(part) if "loss" in m] == [1, 2, 3, 4, 5, 6]
    assert resumed == pytest.approx(full, abs=1e-5)
    if sampling == "balanced":
        summary = json.loads((part / "summary.json").read_text())
        assert summary["balance_repeats"]["STOP"] == 3 and summary["train_examples"] == 24
    assert json.loads((part / "summary.json").read_text())["resumed_from"].endswith("checkpoint-3")
    assert full[0] != pytest.approx(full[-1], abs=1e-3)  # it trained (LoRA on a random base)


@pytest.mark.parametrize("recipe", ["fast_llm_qwen15_1p8b_lora.yaml", "fast_llm_qwen25_1p5b_lora.yaml",
                                    "fast_llm_qwen25_0p5b_lora.yaml"])
def test_each_lora_recipe_trains_its_family(recipe, family_models, sft, tmp_path):
    family = "qwen1.5" if "qwen15" in recipe else "qwen2.5"
    out = tmp_path / "run"
    assert main(["train", str(RECIPES / recipe), f"model.path={family_models[family]}", f"data.dataset={sft}",
                 f"run.output_dir={out}", *ON_CPU, "run.max_steps=2", "optim.per_device_batch_size=4"]) == 0
    adapter = json.loads((out / "model" / "adapter_config.json").read_text())
    assert adapter["base_model_name_or_path"] == str(family_models[family])
    assert adapter["r"] == load_yaml(RECIPES / recipe)["lora"]["r"]
    assert (out / "model" / "adapter_model.safetensors").exists()


def test_recipe_config_errors(family_models, sft, tmp_path):
    recipe = "fast_llm_qwen25_0p5b_lora.yaml"
    with pytest.raises(ConfigError, match="not a local checkpoint"):
        _, cfg = _lora_cfg(recipe, tmp_path / "nowhere", sft, tmp_path / "a")
        from workbench.train.llm import build_trainer

        build_trainer(cfg, Run.open(cfg))
    with pytest.raises(ConfigError, match="global_batch_size"):
        from workbench.train.llm import grad_accumulation

        grad_accumulation(_lora_cfg(recipe, family_models["qwen2.5"], sft, tmp_path / "b",
                                    ["optim.global_batch_size=6", "optim.per_device_batch_size=4"])[1].optim, 1)
    with pytest.raises(ConfigError, match="exactly one"):
        load_recipe_config(RECIPES / "fast_llm_cpu.yaml", ["model.path=/x"])
    with pytest.raises(ConfigError, match="bf16"):
        from workbench.train.llm import sft_config

        _, cfg = load_recipe_config(RECIPES / recipe, [f"model.path={family_models['qwen2.5']}",
                                                       f"run.output_dir={tmp_path / 'c'}", "run.device=cpu"])
        sft_config(cfg, Run.open(cfg))


@pytest.mark.slow
def test_two_process_gloo_run_ends_with_identical_weights(sft, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
           "-m", "workbench.cli", "train", str(RECIPES / "fast_llm_cpu.yaml"), f"data.dataset={sft}",
           f"run.output_dir={out}", *TINY_SCRATCH, "data.max_examples=16", "optim.per_device_batch_size=2",
           "optim.global_batch_size=8", "optim.epochs=2", "run.progress=false"]
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 4  # 16 examples / global batch 8 x 2 epochs
    assert len(summary["rank_param_digests"]) == 2 and summary["ranks_identical"] is True


def test_every_llm_recipe_and_accelerate_config_loads():
    for path in sorted(RECIPES.glob("fast_llm_*.yaml")):
        assert path.read_text().startswith("# workbench train") or "accelerate launch" in path.read_text()[:300]
        extra = [] if "cpu" in path.name else ["model.path=/models/x"]
        mod, cfg = load_recipe_config(path, extra)
        assert mod.__name__ == "workbench.train.llm" and cfg.optim.global_batch_size >= 1
    paper = load_recipe_config(RECIPES / "fast_llm_qwen15_1p8b_lora.yaml", ["model.path=/m"])[1]
    assert (paper.optim.adam_beta1, paper.optim.adam_beta2, paper.optim.lr, paper.optim.global_batch_size,
            paper.optim.epochs, paper.optim.schedule) == (0.9, 0.95, 1e-5, 8, 5, "cosine")
    assert paper.train.bf16 and paper.train.gradient_checkpointing and paper.lora.enabled
    from accelerate.commands.config.config_args import load_config_from_file

    for path in sorted((RECIPES / "accelerate").glob("*.yaml")):
        acc = load_config_from_file(str(path))
        assert acc.num_processes >= 1 and acc.distributed_type is not None, path.name


def test_data_of_a_prompt_version_the_runtime_cannot_render_is_refused(sft, tmp_path):
    from workbench.train.llm import build_trainer

    old = tmp_path / "old"
    old.mkdir()
    rows = [json.loads(line) for line in (sft / "train.jsonl").read_text().splitlines()]
    (old / "train.jsonl").write_text("".join(json.dumps({**r, "prompt_version": "fast-v2"}) + "\n" for r in rows))
    seal(old)
    _, cfg = load_recipe_config(RECIPES / "fast_llm_cpu.yaml", [f"data.dataset={old}", *TINY_SCRATCH,
                                                               f"run.output_dir={tmp_path / 'run'}"])
    with pytest.raises(ConfigError, match=r"old: unknown prompt version 'fast-v2'.*rebuild"):
        build_trainer(cfg, Run.open(cfg))


def test_a_changed_sft_split_is_refused_before_training(sft, tmp_path):
    # 5 rows deleted from a built split: training on what is left would be silent data loss.
    from workbench.train.llm import build_trainer

    bad = tmp_path / "mem"
    shutil.copytree(sft.parent, bad)
    lines = (bad / "sft" / "train.jsonl").read_text().splitlines(keepends=True)
    (bad / "sft" / "train.jsonl").write_text("".join(lines[:-5]))
    _, cfg = load_recipe_config(RECIPES / "fast_llm_cpu.yaml", [f"data.dataset={bad / 'sft'}", *TINY_SCRATCH,
                                                               f"run.output_dir={tmp_path / 'run'}"])
    run = Run.open(cfg)
    try:
        with pytest.raises(LogError, match=r"sft/train.jsonl: changed since the build"):
            build_trainer(cfg, run)
    finally:
        run.close()

