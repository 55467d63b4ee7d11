"""``workbench bench llm-sampling``: what batching by length buys the CPU recipe, side by side in one run.

For each sampling variant (``train.*`` overrides of the recipe): from one epoch of the Trainer's own sampler order
over ``data``, the padding share of the padded micro-batches and their attention cost (sum over batches of batch x longest
length², against the same examples unpadded); then the step time of ``steps`` optimizer steps, measured in
``rounds`` interleaved rounds (variant A, B, C, A, B, C, ...) so that a machine whose speed drifts (a shared VM)
weighs on every variant alike. Ratios are against the first variant.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from workbench.bench.llm import REPO, timed_steps
from workbench.train.harness import Run, load_recipe_config
from workbench.train.llm import build_trainer

VARIANTS: dict[str, list[str]] = {
    "random": ["train.sampling=random"],
    "mega_batches_8": ["train.sampling=group_by_length", "train.group_batches=8"],
    "group_by_length_50": ["train.sampling=group_by_length"],
}


def epoch_padding(trainer, micro_batch: int, global_batch: int) -> dict:
    """Padding share and attention cost of one epoch of ``trainer``'s sampler order, padded per micro-batch of
    ``micro_batch`` (what the collator pads) and counted per optimizer step of ``global_batch`` examples."""
    lengths = [len(ids) for ids in trainer.train_dataset["input_ids"]]
    order = list(trainer._get_train_sampler())
    batches = [order[i:i + micro_batch] for i in range(0, len(order), micro_batch)]
    real = sum(lengths)
    padded = sum(max(lengths[i] for i in b) * len(b) for b in batches)
    quad = sum(max(lengths[i] for i in b) ** 2 * len(b) for b in batches)
    steps = -(-len(order) // global_batch)
    return {"batches": steps, "micro_batches": len(batches), "padding_share": round(1 - real / padded, 4),
            "padded_tokens_per_step": round(padded / steps, 1),
            "attention_cost_vs_unpadded": round(quad / sum(n * n for n in lengths), 4)}


def bench_sampling(data: str, steps: int = 30, rounds: int = 2, threads: int = 0, overrides: list[str] | None = None,
                   variants: dict[str, list[str]] | None = None) -> dict:
    """The variants' padding and interleaved step times on the SFT folder ``data`` (see the module docstring)."""
    variants = variants or VARIANTS
    recipe = REPO / "recipes" / "fast_llm_cpu.yaml"
    common = [f"data.dataset={data}", f"run.threads={threads}", *(overrides or [])]
    out: dict = {"data": str(data), "steps": steps, "rounds": rounds, "variants": {}}
    for name, extra in variants.items():
        with tempfile.TemporaryDirectory() as tmp:
            _, cfg = load_recipe_config(recipe, [*common, *extra, f"run.output_dir={Path(tmp) / 'run'}",
                                                 "run.progress=false", "run.tensorboard=false"])
            trainer = build_trainer(cfg, Run.open(cfg))[0]
            out["variants"][name] = {"overrides": extra, **epoch_padding(trainer, cfg.optim.per_device_batch_size,
                                                                                cfg.optim.global_batch_size),
                                     "step_s_rounds": []}
    for _ in range(rounds):
        for name, extra in variants.items():
            figures = timed_steps(build_trainer, recipe, [*common, *extra], steps)[3]
            out["variants"][name]["step_s_rounds"].append(figures["step_s"])
    first = next(iter(variants))
    for v in out["variants"].values():
        v["step_s"] = round(sum(v["step_s_rounds"]) / len(v["step_s_rounds"]), 4)
    base = out["variants"][first]
    out["ratios_vs_" + first] = {
        name: {"step_s": round(v["step_s"] / base["step_s"], 3),
               "padded_tokens": round(v["padded_tokens_per_step"] / base["padded_tokens_per_step"], 3),
               "attention_cost": round(v["attention_cost_vs_unpadded"] / base["attention_cost_vs_unpadded"], 3)}
        for name, v in out["variants"].items()}
    out["device"] = "cuda" if torch.cuda.is_available() else "cpu"
    out["torch_threads"] = threads or torch.get_num_threads()
    return out
