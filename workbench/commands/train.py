"""``workbench train RECIPE.yaml [key=value ...]``: run a training recipe (the YAML's ``recipe:`` key picks it)."""

from __future__ import annotations

import argparse
import json

TAKES_OVERRIDES = True  # key=value settings go to the strict config loader
HELP = "train a recipe: workbench train recipes/NAME.yaml [key=value ...] (resumes a run folder that has checkpoints)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recipe", help="recipe YAML (recipes/*.yaml); its 'recipe:' key names the recipe module")
    p.epilog = ("key=value overrides any recipe key, e.g. run.output_dir=runs/enc optim.epochs=2 "
                "model.pooling=attention model.use_ego=false run.resume=never run.overwrite=true. "
                "Multi-process: torchrun --nproc_per_node 2 -m workbench.cli train RECIPE.yaml")


def run(args: argparse.Namespace) -> int:
    from workbench.train.harness import train

    summary = train(args.recipe, args.overrides)
    print(json.dumps({k: v for k, v in summary.items() if k != "last"} | {"last": summary.get("last")}, indent=1))
    return 0
