"""Tiny VLM fixtures for tests and ``workbench bench train-vlm``: a small instruct dataset built by the real
instruction builder from the synthetic camera log (:mod:`workbench.testing.camera_logs`), and the tiny model
of each family (:mod:`workbench.testing.tiny_models`) whose processor matches it.

* :func:`make_tiny_instruct(root, box_format)` — ``build instruct`` over 2 synthetic episodes (train
  ``ep000``, val ``ep001``) × ``n_frames`` frames, front camera only, images written at 112 px (aspect kept),
  Qwen pixel bounds 56²..112² (so Qwen2.5-VL boxes are exact for the tiny processor). Returns ``root/out``.
* :func:`build_tiny_vlm(family, out_dir)` — the family's tiny random model + processor
  (:meth:`workbench.models.vlm.VLMFamily.build_tiny`, over the tiny tokenizer of
  :mod:`workbench.testing.tiny_models`), saved; returns the folder. :data:`TINY_MIN_PIXELS` /
  :data:`TINY_MAX_PIXELS` are the bounds both sides use.
"""

from __future__ import annotations

import os
from pathlib import Path

from workbench.builders.instruct import InstructConfig, build_instruct
from workbench.config import load_config
from workbench.logs.spec import adhoc_spec
from workbench.models.vlm import get_family, trainable_families
from workbench.testing import tiny_models
from workbench.testing.camera_logs import SYNTH_CAMERAS, make_synthetic_log

TINY_MIN_PIXELS = 56 * 56
TINY_MAX_PIXELS = 112 * 112
#: The box format each trainable family's tiny instruct set is built in (its own).
BOX_FORMAT = {name: get_family(name).box_format for name in trainable_families()}
RECIPE = {"qwen2.5-vl": "vlm_qwen25vl_7b_lora.yaml", "qwen2-vl": "vlm_qwen2vl_7b_lora.yaml",
          "internvl": "vlm_internvl_8b_lora.yaml"}
#: Overrides that run a GPU recipe on the tiny models on CPU in seconds.
ON_CPU = ["train.bf16=false", "train.gradient_checkpointing=false", "model.dtype=float32", "run.device=cpu",
          "run.progress=false", "run.tensorboard=false", "run.threads=1", "train.dataloader_workers=0",
          "data.eval_split=", f"model.min_pixels={TINY_MIN_PIXELS}", f"model.max_pixels={TINY_MAX_PIXELS}"]


def make_tiny_instruct(root: str | os.PathLike, box_format: str = "qwen2.5-vl", n_frames: int = 4,
                       image_size: int = 112, cameras: int = 1) -> Path:
    """Build a tiny instruct dataset under ``root`` (module docstring; ``cameras`` 1-3 synthetic views per
    sample, source frames 16:9 of at least 320 px and ``image_size`` wide); returns its folder."""
    root = Path(root)
    views = SYNTH_CAMERAS[:cameras]
    width = max(320, image_size)
    log = make_synthetic_log(root / "log", n_episodes=2, n_frames=n_frames, cameras=views, width=width,
                             height=width * 9 // 16)
    spec = adhoc_spec("native", str(log), overrides=["split.mode=lists", "split.train=[ep000]", "split.val=[ep001]"])
    out = root / f"instruct_{box_format}"
    cfg = load_config(InstructConfig, {}, [f"box_format={box_format}", f"image_size={image_size}",
                                           f"min_pixels={TINY_MIN_PIXELS}", f"max_pixels={TINY_MAX_PIXELS}",
                                           f"cameras=[{', '.join(views)}]", "max_empty_share=1.0", "shard_size=50"])
    build_instruct(spec, out, cfg, progress=False)
    return out


def build_tiny_vlm(family: str, out_dir: str | os.PathLike, seed: int = 0) -> Path:
    """The tiny model + processor of ``family`` saved under ``out_dir`` (initialised at
    ``tiny_models.LEARNABLE_INIT_STD`` so a few LoRA steps visibly lower the loss); returns it."""
    out = Path(out_dir)
    if family not in trainable_families():
        raise ValueError(f"no tiny model for family {family!r} (trainable: {trainable_families()})")
    get_family(family).build_tiny(out, tiny_models.build_tiny_tokenizer, seed, TINY_MIN_PIXELS, TINY_MAX_PIXELS,
                                  init_std=tiny_models.LEARNABLE_INIT_STD)
    return out
