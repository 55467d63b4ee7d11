"""A tiny learnable contrastive set for tests and benchmarks (``build contrastive``'s jsonl layout).

Each frame is a small grey image with a white vertical bar whose horizontal position encodes steer and a red
square in the top-left corner when braking, over a random background level with random distractor blocks,
so an encoder can learn both spaces from pixels in seconds while raw pixel similarity cannot.
Image paths are relative to the set folder (as relocatable datasets store them).
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import numpy as np

from workbench.agent.positives import SIGMA_ACT, steer_bin
from workbench.builders.contrastive import ContrastiveConfig
from workbench.builders.manifest import write_manifest

STEER_LEVELS = (-0.6, -0.3, 0.0, 0.3, 0.6)


def _image(steer: float, brake: bool, size: int, rng: np.random.Generator) -> np.ndarray:
    # Background level and distractor blocks vary at random, so raw pixel similarity does not find the labels.
    im = np.full((size, size, 3), rng.integers(40, 140), np.uint8) + rng.integers(0, 20, (size, size, 3), dtype=np.uint8)
    for _ in range(3):
        y0, x0 = rng.integers(0, size - 8, 2)
        im[y0:y0 + 8, x0:x0 + 8] = rng.integers(0, 256, 3)
    x = int(round(size / 2 + steer * size * 0.6))
    im[size // 4:, max(0, x - 2):x + 2] = 255
    if brake:
        im[1:size // 4, 1:size // 4] = (220, 30, 30)
    return im


def make_tiny_contrastive(root: str | os.PathLike, episodes: dict[str, int] | None = None, frames: int = 12,
                          size_px: int = 40, seed: int = 0, sigma_act: float = SIGMA_ACT) -> Path:
    """Write ``root/{split}.jsonl`` + PNGs + ``manifest.json`` (a finished ``build contrastive`` folder in its jsonl
    format, loadable with ``load_dataset_dir``); ``episodes`` maps split -> episode count (default 4 train, 2 val)."""
    import cv2

    root = Path(root)
    rng = np.random.default_rng(seed)
    cfg = ContrastiveConfig(format="jsonl", image_size=size_px, image_ext=".png", sigma_act=sigma_act)
    counts, splits = {}, {}
    for split, n_ep in (episodes or {"train": 4, "val": 2}).items():
        rows = []
        for e in range(n_ep):
            ep = f"{split}-ep{e}"
            (root / "images" / ep).mkdir(parents=True, exist_ok=True)
            for i in range(frames):
                steer = float(rng.choice(STEER_LEVELS) + rng.uniform(-0.01, 0.01))
                brake = bool(rng.random() < 0.4)
                rel = f"images/{ep}/{i:04d}.png"
                cv2.imwrite(str(root / rel), _image(steer, brake, size_px, rng)[:, :, ::-1])
                speed = float(rng.uniform(2.0, 12.0))
                rows.append({"id": f"tiny/{ep}/{i}", "images": [rel], "cameras": ["front"],
                             "ego_state": [0, 0, 0, 1, 0, 0, speed, 0.0, speed], "steer": steer, "brake_on": brake,
                             "brake": float(brake), "throttle": 0.0 if brake else 0.3, "speed_mps": speed,
                             "meta_action": "DC" if brake else "IDLE", "episode_id": ep, "frame_index": i,
                             "timestamp_us": i * 500_000, "dataset": "tiny", "source": "native", "split": split,
                             "steer_bin": int(steer_bin(np.array([steer]), cfg.steer_bins)[0]), "weight": 1.0})
        with open(root / f"{split}.jsonl", "w") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in rows)
        counts[split], splits[split] = len(rows), f"{split}.jsonl"
    write_manifest(root, builder="contrastive", config=cfg, specs=[], counts=counts, splits=splits,
                   info={"images": "copy"})
    return root


#: A recipe for the tiny set: a 2-layer ViT at 32 px, a few seconds per epoch on one core.
TINY_RECIPE = {
    "recipe": "scene_encoder",
    "run": {"seed": 0, "log_every_steps": 1, "progress": False, "tensorboard": False, "device": "cpu"},
    "data": {"val_max_queries": 0},
    "model": {"backbone": "vit_small", "image_size_px": 32, "patch_size_px": 8, "vit_layers": 2, "vit_width": 32,
              "vit_heads": 2, "vit_mlp_dim": 64, "scene_dim": 64, "ego_dim": 32, "head_dim": 32},
    "moco": {"queue_size": 40, "momentum": 0.9, "temperature": 0.1},
    "augment": {"crop_margin": 0.1, "flip_prob": 0.5},
    "optim": {"optimizer": "adamw", "lr": 0.003, "weight_decay": 0.0, "batch_size": 16, "epochs": 2,
              "schedule": "constant"},
}


def tiny_recipe(out_root: str | os.PathLike, data: str | os.PathLike, name: str, **overrides) -> dict:
    """:data:`TINY_RECIPE` training ``data`` into ``out_root/name``; ``section__key=value`` overrides
    (``optim__epochs=2``)."""
    r = copy.deepcopy(TINY_RECIPE)
    r["run"]["output_dir"] = str(Path(out_root) / name)
    r["data"]["dataset"] = str(data)
    for k, v in overrides.items():
        sec, key = k.split("__")
        r[sec][key] = v
    return r


def tiny_decision_label(steer: float, brake: bool, i: int) -> str | None:
    """A decision the tiny images show: braking -> DC, a bar far left/right -> LCL/LCR, else IDLE; every 7th
    frame unknown."""
    if i % 7 == 6:
        return None
    if brake:
        return "DC"
    return "LCL" if steer < -0.45 else "LCR" if steer > 0.45 else "IDLE"


def add_decisions(root: str | os.PathLike) -> Path:
    """Give a :func:`make_tiny_contrastive` set a ``decision`` column (and a manifest over the new bytes)."""
    root = Path(root)
    manifest = json.loads((root / "manifest.json").read_text())
    for name in manifest["splits"].values():
        rows = [json.loads(line) for line in (root / name).read_text().splitlines()]
        for r in rows:
            r["decision"] = tiny_decision_label(r["steer"], r["brake_on"], r["frame_index"])
        (root / name).write_text("".join(json.dumps(r) + "\n" for r in rows))
    cfg = ContrastiveConfig(**{k: v for k, v in manifest["config"].items() if k != "labels"})
    write_manifest(root, builder="contrastive", config=cfg, specs=[], counts=manifest["counts"],
                   splits=manifest["splits"], info=manifest["info"])
    return root


def make_tiny_decision_set(root: str | os.PathLike, episodes: dict[str, int] | None = None) -> Path:
    """A :func:`make_tiny_contrastive` set with the decisions its images show (:func:`tiny_decision_label`)."""
    return add_decisions(make_tiny_contrastive(root, episodes))
