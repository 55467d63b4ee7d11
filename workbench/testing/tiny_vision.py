"""A tiny vision backbone for tests and demos: a torchvision ``VisionTransformer`` (2 layers, width 64, 32 px
input, 8-px patches), random weights saved as safetensors and loaded back.

``build_tiny_vit(out_dir)`` writes ``OUT/model.safetensors`` (the state dict) and ``OUT/config.json`` (the
constructor arguments) and returns the reloaded model; ``load_tiny_vit(out_dir)`` rebuilds it from those two
files. The classification head is replaced by identity, so the model maps ``[B, 3, S, S]`` images to
``[B, hidden_dim]`` features (the class token).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from workbench.fileio import write_text_atomic

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TINY_VIT = {"image_size": 32, "patch_size": 8, "num_layers": 2, "num_heads": 2, "hidden_dim": 64, "mlp_dim": 128}


def _make(cfg: dict) -> Any:
    import torch
    from torchvision.models import VisionTransformer

    model = VisionTransformer(**cfg)
    model.heads = torch.nn.Identity()  # features, not class scores
    return model


def build_tiny_vit(out_dir: str | Path, seed: int = 0, **overrides: int) -> Any:
    """Build a random tiny ViT (``TINY_VIT`` with ``overrides``, e.g. ``image_size=64``), save it, reload it."""
    import torch
    from safetensors.torch import save_file

    cfg = {**TINY_VIT, **overrides}
    torch.manual_seed(seed)
    model = _make(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(out / WEIGHTS_FILE))
    write_text_atomic(out / CONFIG_FILE, json.dumps(cfg, indent=1))
    return load_tiny_vit(out)


def load_tiny_vit(out_dir: str | Path) -> Any:
    """The ViT saved by :func:`build_tiny_vit` (strict: every weight must match)."""
    from safetensors.torch import load_file

    out = Path(out_dir)
    model = _make(json.loads((out / CONFIG_FILE).read_text()))
    model.load_state_dict(load_file(str(out / WEIGHTS_FILE)), strict=True)
    return model.eval()
