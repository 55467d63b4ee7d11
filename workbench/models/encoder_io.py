"""A trained scene encoder on disk, and the preprocessing every user of it shares.

An encoder folder holds ``encoder.safetensors`` (the query encoder's weights), ``encoder.yaml`` (its
:class:`~workbench.models.encoder.EncoderConfig`) and ``preprocess.yaml`` (:class:`Preprocess`: how frames are
stored before the center crop). The folder alone rebuilds the encoder and its input pipeline:
:func:`load_encoder` + :func:`load_preprocess`. Training, evaluation, export and the closed loop all feed it
through :func:`embed_images`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from workbench.config import load_config, load_yaml, save_config
from workbench.errors import ConfigError
from workbench.fileio import atomic_path
from workbench.models.encoder import EncoderConfig, SceneEncoder

#: The 9-value ego vector (``logs.schema.EGO_STATE_LAYOUT``) and its lateral velocity index.
EGO_DIM = 9
EGO_VY = 7

WEIGHTS_FILE = "encoder.safetensors"
CONFIG_FILE = "encoder.yaml"
PREPROCESS_FILE = "preprocess.yaml"


@dataclass
class Preprocess:
    """Frames are squashed to ``stored_size(input, crop_margin)`` px (``cv2.INTER_AREA``), then center-cropped
    to the encoder's input size: the geometry training's random crops were taken from."""

    crop_margin: float = 0.0  # stored side = input side x (1 + crop_margin)

    def validate(self) -> None:
        if self.crop_margin < 0:
            raise ConfigError("crop_margin must be >= 0")


def stored_size(input_px: int, crop_margin: float) -> int:
    return int(round(input_px * (1.0 + crop_margin)))


def center_crop(images: torch.Tensor, size: int) -> torch.Tensor:
    h, w = images.shape[-2:]
    top, left = (h - size) // 2, (w - size) // 2
    return images[..., top:top + size, left:left + size]


def temporal_ego(ego: np.ndarray, idx: np.ndarray, prev: np.ndarray | None, frames: int) -> torch.Tensor:
    """Ego vectors [b, 9 + 3 * (frames - 1)] of rows ``idx``: with ``frames=2`` the change of vx, vy, speed
    since the previous record appended (m/s; braking shows in the speed change, which one frame lacks)."""
    idx = np.asarray(idx)
    e = torch.as_tensor(np.asarray(ego)[idx])
    if frames == 1:
        return e
    if frames != 2 or prev is None:
        raise ConfigError(f"model.frames={frames}: only 1 or 2 frames are supported, and 2 needs previous rows")
    before = torch.as_tensor(np.asarray(ego)[np.asarray(prev)[idx]])
    return torch.cat([e, e[:, EGO_VY - 1:EGO_DIM] - before[:, EGO_VY - 1:EGO_DIM]], dim=1)


def temporal_inputs(images: torch.Tensor, ego: np.ndarray, idx: np.ndarray, prev: np.ndarray | None,
                    frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Encoder inputs of rows ``idx``: uint8 frames [b, V, 3 * frames, S, S] (this frame's channels first,
    then the previous record's) and :func:`temporal_ego`. Inputs that are already stacked (3 * frames
    channels, 9 + 3 * (frames - 1) ego values) with ``prev=None`` pass through: a closed loop stacks its
    previous frame itself."""
    idx = np.asarray(idx)
    if frames > 1 and prev is None and images.shape[2] == 3 * frames and np.shape(ego)[1] == EGO_DIM + 3 * (frames - 1):
        # already stacked by the caller (a closed loop keeping its previous frame and ego state)
        return images[torch.as_tensor(idx)], torch.as_tensor(np.asarray(ego)[idx])
    e = temporal_ego(ego, idx, prev, frames)
    ims = images[torch.as_tensor(idx)]
    if frames == 1:
        return ims, e
    return torch.cat([ims, images[torch.as_tensor(np.asarray(prev)[idx])]], dim=2), e


@torch.no_grad()
def embed_images(encoder: SceneEncoder, images_u8: torch.Tensor, ego: np.ndarray, batch_size: int = 64,
                 device: torch.device | str = "cpu", prev: np.ndarray | None = None,
                 index: np.ndarray | None = None) -> np.ndarray:
    """Tokens float32 [N, 256] of uint8 frames (center crop to the encoder's input size, no augmentation).
    ``prev``: each row's previous row (``FrameRows.prev_index``), needed by a ``frames=2`` encoder;
    ``index``: embed only these rows (in this order)."""
    was = encoder.training
    encoder.eval()
    out = []
    size = encoder.cfg.image_size_px
    index = np.arange(len(images_u8)) if index is None else np.asarray(index)
    for s in range(0, len(index), batch_size):
        ims, e = temporal_inputs(images_u8, ego, index[s:s + batch_size], prev, encoder.cfg.frames)
        x = center_crop(ims, size).float().div(255).to(device)
        out.append(encoder(x, e.to(device)).float().cpu().numpy())
    encoder.train(was)
    return np.concatenate(out) if out else np.zeros((0, encoder.cfg.token_dim), np.float32)


def save_encoder(encoder: SceneEncoder, folder: str | os.PathLike, preprocess: Preprocess) -> dict[str, str]:
    """Weights, architecture and preprocessing into ``folder`` (each file written under a temp name)."""
    folder = Path(folder)
    path = folder / WEIGHTS_FILE
    with atomic_path(path) as tmp:
        save_file({k: v.contiguous() for k, v in encoder.state_dict().items()}, str(tmp))
    save_config(encoder.cfg, folder / CONFIG_FILE)
    save_config(preprocess, folder / PREPROCESS_FILE)
    return {"encoder": str(path)}


def load_preprocess(folder: str | os.PathLike) -> Preprocess:
    """The folder's ``preprocess.yaml``; a run that has not finished yet has only its checkpoints, whose
    training config (``config.yaml``, ``augment.crop_margin``) says the same."""
    folder = Path(folder)
    if (folder / PREPROCESS_FILE).exists():
        return load_config(Preprocess, folder / PREPROCESS_FILE)
    if (folder / "checkpoints" / "latest.txt").exists() and (folder / "config.yaml").exists():
        margin = load_yaml(folder / "config.yaml").get("augment", {}).get("crop_margin", 0.0)
        return Preprocess(crop_margin=float(margin))
    raise ConfigError(f"{folder}: no {PREPROCESS_FILE} (an encoder folder holds {WEIGHTS_FILE}, {CONFIG_FILE} "
                      f"and {PREPROCESS_FILE})")


def load_encoder(folder: str | os.PathLike, map_location: str = "cpu") -> SceneEncoder:
    """The query encoder of an encoder folder or a run folder: ``encoder.safetensors`` when training finished,
    else the latest checkpoint's. The architecture comes from the folder alone (``encoder.yaml`` / the
    checkpoint)."""
    folder = Path(folder)
    final = folder / WEIGHTS_FILE
    if final.exists():
        cfg = load_config(EncoderConfig, folder / CONFIG_FILE)
        cfg.pretrained = None  # the weights below replace any initial backbone weights
        enc = SceneEncoder(cfg)
        enc.load_state_dict(load_file(str(final), device=map_location))
        return enc.eval()
    latest = folder / "checkpoints" / "latest.txt"
    if not latest.exists():
        raise ConfigError(f"{folder}: not a scene-encoder folder (no {WEIGHTS_FILE}, no checkpoints/latest.txt)")
    state = torch.load(folder / "checkpoints" / latest.read_text().strip(), map_location=map_location,
                       weights_only=False)
    cfg = state["model_config"]
    cfg.pretrained = None
    enc = SceneEncoder(cfg)
    enc.load_state_dict({k.removeprefix("encoder_q."): v for k, v in state["moco"].items()
                         if k.startswith("encoder_q.")})
    return enc.eval()
