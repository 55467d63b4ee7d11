"""The tiny parts of an export bundle, each made by the real command or recipe, for bundle and runner tests:
a simulator collection (expert + teacher episodes) -> memory bank with few-shot SFT examples -> contrastive set
-> a 2-layer scene encoder (:data:`~workbench.testing.tiny_contrastive.TINY_RECIPE`) -> a from-scratch tiny
fast LLM (:func:`~workbench.testing.tiny_sft.train_tiny_fast_llm`) -> ``workbench export bundle``. About
30-40 s on one core; the LLM is far too small to drive well (most answers fall back), which the tests count.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path


def build_tiny_parts(root: str | os.PathLike, *, episodes: int = 4, steps: int = 12, seed: int = 5,
                     llm_epochs: int = 1) -> dict[str, Path]:
    """Collect, build, train; returns the paths ``sim``, ``memory``, ``contrastive``, ``encoder``, ``llm``."""
    from workbench.cli import main
    from workbench.testing.tiny_contrastive import TINY_RECIPE
    from workbench.testing.tiny_sft import train_tiny_fast_llm
    from workbench.train.harness import train

    root = Path(root)
    p = {k: root / k for k in ("sim", "memory", "contrastive", "encoder", "llm")}
    steps_run = [
        ["collect", "--sim", "highway", "--scenario", "highway", "--episodes", str(episodes), "--steps", str(steps),
         "--seed", str(seed), "--policy", "mix", "--out", str(p["sim"]), "--no-progress"],
        ["build", "memory", "--source", "native", "--input", str(p["sim"]), "--out", str(p["memory"]),
         "--teacher", "analytic", "--fewshot", "fewshot.key=ego", "fewshot.k=1"],
        ["build", "contrastive", "--source", "native", "--input", str(p["sim"]), "--out", str(p["contrastive"])],
    ]
    for argv in steps_run:
        if main(argv) != 0:
            raise RuntimeError(f"tiny bundle parts: `workbench {' '.join(argv)}` failed")
    recipe = copy.deepcopy(TINY_RECIPE)
    recipe["run"]["output_dir"] = str(p["encoder"])
    recipe["data"]["dataset"] = str(p["contrastive"])
    recipe["optim"]["epochs"] = 1
    train(recipe)
    train_tiny_fast_llm(p["llm"], p["memory"] / "sft", epochs=llm_epochs,
                        extra=["model.scratch.max_position_embeddings=4096"])
    return p


def build_tiny_bundle(root: str | os.PathLike, **kw) -> tuple[Path, dict[str, Path]]:
    """:func:`build_tiny_parts` + ``workbench export bundle``; returns (bundle folder, parts)."""
    from workbench.cli import main

    parts = build_tiny_parts(root, **kw)
    bundle = Path(root) / "bundle"
    argv = ["export", "bundle", "--encoder", str(parts["encoder"]), "--memory", str(parts["memory"]), "--llm",
            str(parts["llm"]), "--out", str(bundle)]
    if main(argv) != 0:
        raise RuntimeError("tiny bundle: export bundle failed")
    return bundle, parts
