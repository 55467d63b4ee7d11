"""``workbench bench train-llm``: where the fast-system LLM's training time goes, side by side for the CPU
recipe (from scratch, full fine-tuning) and a tiny LoRA run: data collation time per optimizer step against the
whole step (goal: collation <= 10 %), tokens/s (non-padding input tokens), peak memory (CUDA: per run; CPU: the
process peak RSS so far, so the second run's figure includes the first's).

Both runs go through the recipe's own trainer (``workbench.train.llm.build_trainer``) with the collator wrapped
by a timer (in-process: ``train.dataloader_workers=0``), ``steps`` optimizer steps each, on ``data`` (an SFT
folder) or, by default, a tiny generated set.
"""

from __future__ import annotations

import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from workbench.testing.tiny_sft import make_tiny_sft, sft_texts
from workbench.train.harness import Run, load_recipe_config
from workbench.train.llm import build_trainer
from workbench.train.llm_scratch import save_family_tiny_lm
from workbench.train.sft_data import load_sft_rows

REPO = Path(__file__).resolve().parents[2]


class TimedCollator:
    """Wraps a collator; sums its wall time and the non-padding tokens it emits."""

    def __init__(self, inner: Any):
        self.inner, self.seconds, self.calls, self.tokens = inner, 0.0, 0, 0

    def __call__(self, examples: list) -> Any:
        t0 = time.perf_counter()
        batch = self.inner(examples)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        mask = batch.get("attention_mask")
        self.tokens += int(mask.sum()) if mask is not None else int(batch["input_ids"].numel())
        return batch


def _peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 if sys.platform != "darwin" else kb / 2**20


def timed_steps(build_trainer: Any, recipe: Path, overrides: list[str], steps: int, forced: tuple[str, ...] = (),
                warmup_batch: bool = False) -> tuple[Any, dict, TimedCollator, dict]:
    """Train ``steps`` optimizer steps of ``recipe`` with the recipe's own ``build_trainer`` in a temporary run
    folder, its collator timed (``warmup_batch``: one untimed batch first). Returns the config, the trainer's
    counts, the timed collator and the figures every training bench reports."""
    with tempfile.TemporaryDirectory() as tmp:
        _, cfg = load_recipe_config(recipe, [*overrides, f"run.output_dir={tmp}/run", f"run.max_steps={steps}",
                                             "run.progress=false", "run.tensorboard=false",
                                             "run.checkpoint_every_steps=100000", *forced])
        run = Run.open(cfg)
        trainer, _, counts = build_trainer(cfg, run)
        if warmup_batch:
            trainer.data_collator([trainer.train_dataset[i] for i in range(cfg.optim.per_device_batch_size)])
        timed = TimedCollator(trainer.data_collator)
        trainer.data_collator = timed
        if torch.cuda.is_available():
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        trainer.train()
        wall = time.perf_counter() - t0
        done = trainer.state.global_step
        params = sum(p.numel() for p in trainer.model.parameters())
        trainable = sum(p.numel() for p in trainer.model.parameters() if p.requires_grad)
        run.close()
    step_s, collate_s = wall / max(done, 1), timed.seconds / max(done, 1)
    figures = {"steps": done, "global_batch": cfg.optim.global_batch_size, "params": params, "trainable": trainable,
               "tokens_mean": counts["tokens_mean"], "step_s": round(step_s, 4),
               "collate_s_per_step": round(collate_s, 5),
               "collate_share": round(collate_s / step_s, 4) if step_s else None,
               "tokens_per_s": round(timed.tokens / wall, 1) if wall else None,
               "process_peak_rss_mb": round(_peak_rss_mb(), 1),
               "peak_cuda_mb": round(torch.cuda.max_memory_allocated() / 2**20, 1) if torch.cuda.is_available()
               else None, "wall_s": round(wall, 3)}
    return cfg, counts, timed, figures


def bench_one(recipe: Path, overrides: list[str], steps: int) -> dict:
    """Train ``steps`` optimizer steps of ``recipe`` in a temporary run folder and time them."""
    return timed_steps(build_trainer, recipe, overrides, steps)[3]


def bench_train_llm(data: str | None = None, steps: int = 4, cpu_overrides: list[str] | None = None,
                    threads: int = 0) -> dict:
    """Both runs on ``data`` (default: ``make_tiny_sft`` with k=3); ``cpu_overrides`` shrink the CPU recipe;
    ``threads`` > 0 sets torch's CPU threads in both (``run.threads``)."""
    with tempfile.TemporaryDirectory() as tmp:
        sft = Path(data) if data else make_tiny_sft(Path(tmp) / "mem", k=3)
        base = save_family_tiny_lm(Path(tmp) / "tiny_qwen25", sft_texts(sft) if not data else
                                   _sample_texts(sft), "qwen2.5")
        common = [f"data.dataset={sft}", f"run.threads={threads}"]
        cpu = bench_one(REPO / "recipes" / "fast_llm_cpu.yaml", [*common, *(cpu_overrides or [])], steps)
        lora = bench_one(REPO / "recipes" / "fast_llm_qwen25_0p5b_lora.yaml",
                         [*common, f"model.path={base}", "model.dtype=float32", "train.bf16=false",
                          "train.gradient_checkpointing=false", "run.device=cpu", "data.eval_split=",
                          "train.dataloader_workers=0"], steps)  # collation in-process, so it is timed
    return {"data": str(data or "tiny generated set (k=3)"), "steps": steps, "cpu_recipe": cpu, "tiny_lora": lora,
            "ratios": {"cpu_collate_share": cpu["collate_share"], "lora_collate_share": lora["collate_share"],
                       "cpu_vs_lora_tokens_per_s": round(cpu["tokens_per_s"] / lora["tokens_per_s"], 3)
                       if lora["tokens_per_s"] else None},
            "device": "cuda" if torch.cuda.is_available() else "cpu",
            "torch_threads": threads or torch.get_num_threads()}


def _sample_texts(sft: Path) -> list[str]:
    return list(dict.fromkeys(m["content"] for r in load_sft_rows(sft, "train", 400) for m in r["messages"]))
