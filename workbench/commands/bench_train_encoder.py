"""``workbench bench train-encoder``: a scene-encoder training step vs the backbone's forward+backward alone."""

from __future__ import annotations

import argparse
import json

TAKES_OVERRIDES = True  # key=value settings go to the strict config loader
HELP = "benchmark a scene-encoder MoCo step vs backbone forward+backward on the same batch (ratio, images/s, peak memory)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--recipe", default="recipes/scene_encoder_cpu.yaml",
                   help="recipe YAML whose model/moco/optim.batch_size are measured (default the CPU recipe)")
    p.add_argument("--batch-size", type=int, help="override the recipe's batch size")
    p.add_argument("--seconds", type=float, default=5.0, help="minimum seconds per measurement (best call kept)")
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    p.add_argument("--out", default="bench/train-encoder.json", help="JSON output path")


def run(args: argparse.Namespace) -> int:
    from workbench.bench.encoder import bench_train_encoder
    from workbench.fileio import write_json_atomic
    from workbench.train.harness import load_recipe_config

    _, cfg = load_recipe_config(args.recipe, args.overrides)
    res = bench_train_encoder(cfg.model, cfg.moco, args.batch_size or cfg.optim.batch_size, args.seconds, args.device)
    res["recipe"] = args.recipe
    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(args.out, res)}")
    return 0
