"""A tiny learnable memory bank + few-shot SFT set for LLM tests and benchmarks (the layout of
``workbench build memory --fewshot``: ``root/bank.jsonl`` ... and ``root/sft/{train,val}.jsonl``).

Four scene kinds, each with its own description D, reasoning R and decision S, so the decision follows from a
phrase of D (a red light -> STOP, a slow car close ahead -> DC, a clear road below the limit -> AC, at the limit
-> IDLE) and a small model learns it in a few dozen steps. Exemplars are retrieved by the real few-shot
builder (ego-state key: no embedding model), never from the query's own episode.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from workbench.agent.memory import BANK_FILE, Experience, MemoryBank, SourceRef
from workbench.agent.memory_config import FewShotConfig
from workbench.builders.manifest import write_manifest
from workbench.builders.memory.fewshot import build_fewshot
from workbench.train.harness import train

KINDS = {
    "red": ("A red traffic light is ahead.", "The light ahead is red. Rule: stop at a red light.", "STOP"),
    "lead": ("A slow car is close ahead in the ego lane.", "The car ahead is slow and close. Rule: keep a safe gap.",
             "DC"),
    "clear": ("The way ahead is clear.", "The road is clear and I am below the limit. Rule: drive near the limit.",
              "AC"),
    "cruise": ("Traffic flows at the limit.", "I am at the limit and the lane is clear. Rule: keep the lane.",
               "IDLE"),
}


def tiny_experiences(episodes: dict[str, int] | None = None, frames: int = 8, seed: int = 0) -> list:
    """Experiences of ``episodes`` (split -> count; default 6 train, 3 val) x ``frames``, kinds cycling."""
    rng = np.random.default_rng(seed)
    kinds = list(KINDS)
    out = []
    for split, n_ep in (episodes or {"train": 6, "val": 3}).items():
        for e in range(n_ep):
            ep = f"{split}-ep{e}"
            for i in range(frames):
                kind = kinds[(i + e) % len(kinds)]
                scene, why, action = KINDS[kind]
                speed = float(np.round(rng.uniform(5, 15), 1))
                ego = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, speed, 0.0, speed]
                out.append(Experience(
                    id=f"{ep}/{i}", source_ref=SourceRef("tiny", ep, i, i * 500_000),
                    description=f"Ego follows the lane at {speed:.1f} m/s. {scene}",
                    ego_text=f"Your current speed is {speed:.1f} m/s, navigation: follow the lane.",
                    reasoning=why, decision=action, split=split, ego_state=ego, extras={"kind": kind},
                    teacher={"name": "tiny", "rule_id": kind}))
    return out


def make_tiny_sft(root: str | os.PathLike, k: int = 1, episodes: dict[str, int] | None = None, frames: int = 8,
                  seed: int = 0) -> Path:
    """Write the bank, its few-shot SFT examples and the build's ``manifest.json`` (what consumers check) under
    ``root``; returns ``root/sft``."""
    root = Path(root)
    bank = MemoryBank(tiny_experiences(episodes, frames, seed))
    bank.save(root, overwrite=True)
    cfg = FewShotConfig(enabled=True, k=k, key="ego")
    build_fewshot(bank, root / "sft", cfg)
    seal(root, cfg, {s: BANK_FILE for s in bank.compute_stats()["splits"]})
    return root / "sft"


def seal(folder: str | os.PathLike, config: object = None, splits: dict[str, str] | None = None) -> Path:
    """Write ``manifest.json`` over a hand-made SFT folder, as a build does last (consumers refuse files no
    manifest lists): for tests that edit rows on purpose."""
    folder = Path(folder)
    splits = splits or {p.stem: p.name for p in sorted(folder.glob("*.jsonl"))}
    counts = {s: sum(1 for line in open(folder / f) if line.strip()) for s, f in splits.items()}
    write_manifest(folder, builder="memory", config=config or {}, specs=[], counts=counts, splits=splits)
    return folder


def sft_texts(sft_dir: str | os.PathLike) -> list[str]:
    """Every message text of an SFT folder (to train a test tokenizer on)."""
    texts = []
    for f in sorted(Path(sft_dir).glob("*.jsonl")):
        for line in f.read_text().splitlines():
            texts += [m["content"] for m in json.loads(line)["messages"]]
    return list(dict.fromkeys(texts))


#: Overrides that shrink recipes/fast_llm_cpu.yaml to a seconds-long tiny model.
TINY_SCRATCH = ["model.scratch.vocab_size=800", "model.scratch.hidden_size=64", "model.scratch.intermediate_size=128",
                "model.scratch.num_hidden_layers=2", "model.scratch.num_attention_heads=4",
                "model.scratch.num_key_value_heads=2"]


def train_tiny_fast_llm(out: str | os.PathLike, sft_dir: str | os.PathLike, epochs: int = 12,
                        extra: list[str] | None = None) -> Path:
    """Train the CPU recipe, shrunk, on a tiny SFT set (the ``workbench train`` function); returns the run
    folder. After the default 12 epochs over ``make_tiny_sft``'s 48 examples it answers in the ``## Decision``
    format."""
    recipe = Path(__file__).resolve().parents[2] / "recipes" / "fast_llm_cpu.yaml"
    train(recipe, [f"data.dataset={sft_dir}", f"run.output_dir={out}", *TINY_SCRATCH,
                   f"optim.epochs={epochs}", "optim.lr=0.005", "optim.warmup_steps=5", "run.progress=false",
                   "run.threads=1", "run.tensorboard=false", "run.checkpoint_every_steps=0", *(extra or [])])
    return Path(out)
