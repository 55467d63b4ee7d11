"""``workbench bench train-llm``: collation vs step time, tokens/s, peak memory of the LLM recipes."""

from __future__ import annotations

import argparse
import json

TAKES_OVERRIDES = True  # key=value settings go to the strict config loader
HELP = "benchmark LLM SFT training: collation time per step vs step time, tokens/s, peak memory (CPU recipe, tiny LoRA)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", help="SFT folder to train on (default: a tiny generated set)")
    p.add_argument("--steps", type=int, default=4, help="optimizer steps per run (default 4)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default; 1 on a shared machine)")
    p.add_argument("--out", default="bench/train-llm.json", help="JSON output path")
    p.epilog = "key=value overrides apply to the CPU recipe, e.g. model.scratch.hidden_size=64"


def run(args: argparse.Namespace) -> int:
    from workbench.bench.llm import bench_train_llm
    from workbench.fileio import write_json_atomic

    res = bench_train_llm(args.data, args.steps, args.overrides, args.threads)
    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(args.out, res)}")
    return 0
