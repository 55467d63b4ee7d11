"""The tiny parts of an export bundle, each made by the real command or recipe, for bundle and runner tests:
a simulator collection (expert + teacher episodes) -> memory bank with few-shot SFT examples -> contrastive set
-> a 2-layer scene encoder (:data:`~workbench.testing.tiny_contrastive.TINY_RECIPE`) -> a from-scratch tiny
fast LLM (:func:`~workbench.testing.tiny_sft.train_tiny_fast_llm`) -> ``export_bundle``. About
30-40 s on one core; the LLM is far too small to drive well (most answers fall back), which the tests count.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

from workbench.agent.memory_config import MemoryConfig
from workbench.builders.contrastive import ContrastiveConfig, build_contrastive
from workbench.builders.memory.bank import build_memory
from workbench.config import load_config
from workbench.export.bundle import export_bundle
from workbench.logs.spec import adhoc_spec
from workbench.sim.recorder import CollectConfig, collect
from workbench.testing.tiny_contrastive import TINY_RECIPE
from workbench.testing.tiny_sft import train_tiny_fast_llm
from workbench.train.harness import train


def build_tiny_parts(root: str | os.PathLike, *, episodes: int = 4, steps: int = 12, seed: int = 5,
                     llm_epochs: int = 1) -> dict[str, Path]:
    """Collect, build, train; returns the paths ``sim``, ``memory``, ``contrastive``, ``encoder``, ``llm``."""
    root = Path(root)
    p = {k: root / k for k in ("sim", "memory", "contrastive", "encoder", "llm")}
    collect(load_config(CollectConfig, None, ["scenarios=[highway]", f"episodes={episodes}", f"sim.steps={steps}",
                                              f"seed={seed}", "policy=mix"]), p["sim"], progress=False)
    spec = adhoc_spec("native", str(p["sim"]))
    build_memory(spec, p["memory"], load_config(MemoryConfig, None, ["teacher=analytic", "fewshot.enabled=true",
                                                                     "fewshot.key=ego", "fewshot.k=1"]))
    build_contrastive([spec], p["contrastive"], ContrastiveConfig(), progress=False)
    recipe = copy.deepcopy(TINY_RECIPE)
    recipe["run"]["output_dir"] = str(p["encoder"])
    recipe["data"]["dataset"] = str(p["contrastive"])
    recipe["optim"]["epochs"] = 1
    recipe["model"]["frames"] = 2  # temporal, as the CPU recipes: a query sees the frame before it too
    train(recipe)
    train_tiny_fast_llm(p["llm"], p["memory"] / "sft", epochs=llm_epochs,
                        extra=["model.scratch.max_position_embeddings=4096"])
    return p


def build_tiny_bundle(root: str | os.PathLike, **kw) -> tuple[Path, dict[str, Path]]:
    """:func:`build_tiny_parts` + ``workbench export bundle``; returns (bundle folder, parts)."""
    parts = build_tiny_parts(root, **kw)
    bundle = Path(root) / "bundle"
    export_bundle(parts["encoder"], parts["memory"], parts["llm"], bundle)
    return bundle, parts
