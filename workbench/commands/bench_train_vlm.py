"""``workbench bench train-vlm``: collation vs step time, samples/s, peak memory of the VLM recipe per family."""

from __future__ import annotations

import argparse
import json

TAKES_OVERRIDES = True  # key=value settings go to every run's strict recipe config
HELP = ("benchmark VLM LoRA SFT: collation time per step vs step time (goal <= 10%), samples/s, peak memory "
        "(tiny Qwen2.5-VL, Qwen2-VL, InternVL; or one real checkpoint)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--family", action="append", choices=["qwen2.5-vl", "qwen2-vl", "internvl"],
                   help="family to run (repeatable; default: all three)")
    p.add_argument("--steps", type=int, default=4, help="optimizer steps per run (default 4)")
    p.add_argument("--batch", type=int, default=2, help="samples per step (default 2)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default; 1 on a shared machine)")
    p.add_argument("--model", help="a real checkpoint folder (needs one --family and --data)")
    p.add_argument("--data", help="instruct folder to train on (default: a tiny built set per family)")
    p.add_argument("--image-size", type=int, default=112, help="px of the tiny set's written images (default 112)")
    p.add_argument("--cameras", type=int, default=1, choices=[1, 2, 3], help="views per tiny sample (default 1)")
    p.add_argument("--out", default="bench/train-vlm.json", help="JSON output path")
    p.epilog = "key=value overrides apply to every run's recipe, e.g. lora.r=4 train.gradient_checkpointing=true"


def run(args: argparse.Namespace) -> int:
    from workbench.bench.vlm import FAMILIES, REPO, bench_train_vlm
    from workbench.fileio import write_json_atomic
    from workbench.testing.tiny_vlm import RECIPE
    from workbench.train.harness import load_recipe_config

    families = tuple(args.family or FAMILIES)
    for fam in families:  # a typo in an override is reported before any model is built
        load_recipe_config(REPO / "recipes" / RECIPE[fam], [*args.overrides, "model.path=/x"])
    res = bench_train_vlm(families, args.steps, args.batch, args.threads, args.data, args.model, args.overrides,
                          args.image_size, args.cameras)
    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(args.out, res)}")
    return 0
