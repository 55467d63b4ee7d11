"""``workbench bench train-vlm``: where the VLM recipe's training time goes, side by side for each family's tiny
model (or one real checkpoint with ``model`` + ``family``): data collation time per optimizer step (image
decode, chat template, processor, labels) against the whole step (goal: collation <= 10 %), samples/s and
tokens/s, peak memory (CUDA: per run; CPU: the process peak RSS so far, so a later run's figure includes the
earlier ones').

Each run goes through the recipe's own trainer (``workbench.train.vlm.build_trainer``, the family's recipe
YAML) with the collator wrapped by a timer (in-process: ``train.dataloader_workers=0``, so it is the serial
cost a worker pool would hide; one untimed warm-up batch first), ``steps`` optimizer steps, on a tiny built instruct set
(``workbench.testing.tiny_vlm.make_tiny_instruct``) or ``data``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from workbench.bench.llm import timed_steps
from workbench.models.vlm import trainable_families
from workbench.testing.tiny_vlm import BOX_FORMAT, ON_CPU, RECIPE, build_tiny_vlm, make_tiny_instruct
from workbench.train.vlm import build_trainer

REPO = Path(__file__).resolve().parents[2]
FAMILIES = tuple(trainable_families())
GOAL_COLLATE_SHARE = 0.10


def bench_one(recipe: Path, overrides: list[str], steps: int) -> dict:
    """Train ``steps`` optimizer steps of ``recipe`` in a temporary run folder and time them."""
    # one untimed batch first: the first processor call and template compile are one-off costs
    cfg, counts, timed, figures = timed_steps(build_trainer, recipe, overrides, steps,
                                              forced=("train.dataloader_workers=0",), warmup_batch=True)
    wall = figures["wall_s"]
    samples = timed.calls * cfg.optim.per_device_batch_size
    return {"family": cfg.model.family, **figures,
            "images_per_sample": round(counts["images"] / counts["train_examples"], 2),
            "collate_ms_per_sample": round(1000 * timed.seconds / max(samples, 1), 2),
            "samples_per_s": round(samples / wall, 2) if wall else None}


def bench_train_vlm(families: tuple[str, ...] = FAMILIES, steps: int = 4, batch: int = 2, threads: int = 0,
                    data: str | None = None, model: str | None = None, overrides: list[str] | None = None,
                    image_size: int = 112, cameras: int = 1) -> dict:
    """One run per family on its tiny model (``model`` given: that checkpoint, ``families`` = its one family,
    on ``data``); ``overrides`` go to every run's recipe. The tiny set's images are written at ``image_size``
    px with ``cameras`` views per sample (448 and 3: the decode cost of real data; the tiny processors still
    feed the model at most 112 px)."""
    if model and (len(families) != 1 or not data):
        raise ValueError("--model needs exactly one --family and --data")
    on_device = [] if model else ON_CPU  # a real checkpoint runs its recipe as written (plus ``overrides``)
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fam in families:
            ds = data or str(make_tiny_instruct(Path(tmp) / fam, BOX_FORMAT[fam], n_frames=steps * batch,
                                                image_size=image_size, cameras=cameras))
            path = model or str(build_tiny_vlm(fam, Path(tmp) / f"model_{fam}"))
            runs[fam] = bench_one(REPO / "recipes" / RECIPE[fam],
                                  [f"model.path={path}", f"data.dataset={ds}", *on_device, f"run.threads={threads}",
                                   f"optim.per_device_batch_size={batch}", f"optim.global_batch_size={batch}",
                                   "data.eval_split=", *(overrides or [])], steps)
    shares = {f: r["collate_share"] for f, r in runs.items()}
    return {"data": data or f"tiny built instruct set ({cameras} camera(s), {image_size} px)",
            "model": model or "tiny random models",
            "steps": steps, "batch": batch, "runs": runs,
            "ratios": {"collate_share": shares, "goal_collate_share": GOAL_COLLATE_SHARE,
                       "within_goal": {f: s is not None and s <= GOAL_COLLATE_SHARE for f, s in shares.items()}},
            "device": "cuda" if torch.cuda.is_available() else "cpu", "torch_threads": threads or torch.get_num_threads()}
