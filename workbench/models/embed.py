"""Scene tokens of memory-bank records and of live frames, with one trained scene encoder.

One preprocessing for both, so a bank embedded here and a query embedded in the closed loop share one
embedding space: every camera image (RGB uint8) is squashed to the run's stored size (the input size plus the
training crop margin of the encoder folder's ``preprocess.yaml``, ``cv2.INTER_AREA``, as
``train.data.decode_images`` does) and center-cropped (``models.encoder_io.embed_images``); the ego state is the
9-value ``ego_state_vector``. A temporal encoder (``frames=2``) also sees the previous frame: its channels stacked
after this frame's and the change of vx, vy, speed since it appended to the ego vector, as in training (an
episode's first frame is its own previous one).

* :class:`FrameEmbedder` — ``FrameEmbedder.from_folder(RUN)`` (a run or an exported encoder folder); ``embed([views...], ego) -> float32 [D]``,
  ``embed_many``.
* :func:`bank_tokens` — tokens [N, D] for every record of a memory-bank folder, the record's frame found in
  the logs the bank was built from (``config.yaml`` ``specs``: the native frame folders the simulator writes;
  the record id's first part names the spec).
* :func:`write_bank_tokens` — the same written as ``.npy`` aligned with ``bank.jsonl``: the file
  ``workbench build memory ... fewshot.tokens=FILE`` takes, and the bundle's ``memory/tokens.npy``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from workbench.agent.memory import load_experiences
from workbench.config import load_yaml
from workbench.errors import ConfigError, LogError
from workbench.fileio import atomic_path
from workbench.logs.native import episode_folder_name, read_episode_dir
from workbench.logs.schema import ego_state_vector
from workbench.models.encoder_io import (
    EGO_DIM,
    EGO_VY,
    embed_images,
    load_encoder,
    load_preprocess,
    stored_size,
)


def squash(image_rgb: np.ndarray, size_px: int) -> np.ndarray:
    """uint8 [3, size, size] from an RGB H×W×3 image (aspect not kept, as in training)."""
    import cv2

    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ConfigError(f"expected an RGB image H×W×3, got shape {image_rgb.shape}")
    return cv2.resize(np.ascontiguousarray(image_rgb), (size_px, size_px), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)


class FrameEmbedder:
    """A scene encoder in eval mode with its preprocessing (see the module docstring)."""

    def __init__(self, encoder, crop_margin: float = 0.0, device: str = "cpu"):
        self.encoder = encoder.to(device).eval()
        self.device = device
        self.crop_margin = float(crop_margin)
        self.stored_px = stored_size(encoder.cfg.image_size_px, self.crop_margin)
        self.dim = int(encoder.cfg.token_dim)

    @classmethod
    def from_folder(cls, folder: str | os.PathLike, device: str = "cpu") -> FrameEmbedder:
        """The encoder and preprocessing of an encoder folder (a training run or a bundle's ``encoder/``)."""
        return cls(load_encoder(folder), load_preprocess(folder).crop_margin, device)

    @property
    def frames(self) -> int:
        """Frames the encoder sees: 2 for a temporal encoder (this frame and the previous one)."""
        return int(getattr(self.encoder.cfg, "frames", 1))

    def embed_many(self, views: Sequence[Sequence[np.ndarray]], ego: np.ndarray, batch_size: int = 32,
                   prev_views: Sequence[Sequence[np.ndarray]] | None = None,
                   prev_ego: np.ndarray | None = None) -> np.ndarray:
        """Tokens float32 [N, D]: ``views[i]`` the camera images of item i, ``ego`` [N, 9]. A temporal encoder
        (``frames == 2``) also takes each item's previous frame (``prev_views``, ``prev_ego``; an episode's first
        frame is its own previous one, as in training); without them the item itself is used."""
        import torch

        if len(views) == 0:
            return np.zeros((0, self.dim), np.float32)
        arr = np.stack([np.stack([squash(v, self.stored_px) for v in item]) for item in views])
        ego = np.asarray(ego, np.float32).reshape(len(views), -1)
        if self.frames == 2:
            before = arr if prev_views is None else np.stack(
                [np.stack([squash(v, self.stored_px) for v in item]) for item in prev_views])
            pego = ego if prev_ego is None else np.asarray(prev_ego, np.float32).reshape(len(views), -1)
            arr = np.concatenate([arr, before], axis=2)  # [N, V, 6, S, S]: this frame's channels first
            ego = np.concatenate([ego, ego[:, EGO_VY - 1:EGO_DIM] - pego[:, EGO_VY - 1:EGO_DIM]], axis=1)
        with torch.inference_mode():
            return embed_images(self.encoder, torch.from_numpy(arr), ego, batch_size, self.device).astype(np.float32)

    def embed(self, views: Sequence[np.ndarray], ego: np.ndarray, prev_views: Sequence[np.ndarray] | None = None,
              prev_ego: np.ndarray | None = None) -> np.ndarray:
        return self.embed_many([views], np.asarray(ego, np.float32)[None],
                               prev_views=None if prev_views is None else [prev_views],
                               prev_ego=None if prev_ego is None else np.asarray(prev_ego, np.float32)[None])[0]


def _read_rgb(path: str, record: str) -> np.ndarray:
    import cv2

    im = cv2.imread(path, cv2.IMREAD_COLOR)
    if im is None:
        raise LogError("image missing or undecodable", file=path, record=record, field="images")
    return im[:, :, ::-1]


@dataclasses.dataclass(frozen=True)
class BankFrame:
    """Where an experience's source frame lives: its image paths (one per camera, sorted by camera name), the
    previous frame's paths and ego state (an episode's first frame stands for its own previous)."""

    paths: list[str]
    previous_paths: list[str]
    previous_ego: list[float]


def bank_frames(bank_dir: str | os.PathLike, experiences: Sequence) -> list[BankFrame]:
    """The :class:`BankFrame` of each experience, read from the logs the bank was built from (one read per
    episode: a bank at stride > 1 holds no record of the previous frame)."""
    cfg_file = Path(bank_dir) / "config.yaml"
    if not cfg_file.exists():
        raise ConfigError(f"{cfg_file}: the bank's build config is missing; it names the logs whose frames to embed")
    specs = load_yaml(cfg_file).get("specs") or []
    inputs = {s.get("name"): s for s in specs if isinstance(s, dict)}
    episodes: dict[tuple[str, str], dict[int, BankFrame]] = {}
    out = []
    for e in experiences:
        ref = e.source_ref
        name = e.id.split("/", 1)[0]
        spec = inputs.get(name) or (next(iter(inputs.values())) if len(inputs) == 1 else None)
        if ref is None or spec is None:
            raise LogError(f"no source frame for this record (spec {name!r} not in {sorted(inputs)})",
                           file=str(cfg_file), record=e.id, field="source_ref")
        if spec.get("source") != "native":
            raise ConfigError(f"{cfg_file}: spec {name!r} is a {spec.get('source')!r} log; embedding bank frames "
                              "is implemented for native frame folders (the simulator's)")
        key = (spec["input"], ref.episode_id)
        if key not in episodes:
            ep_dir = Path(spec["input"]) / episode_folder_name(ref.episode_id)
            if not ep_dir.is_dir():
                raise LogError("episode folder missing", file=str(ep_dir), record=e.id, field="source_ref.episode_id")
            frames = sorted(read_episode_dir(ep_dir).frames, key=lambda f: f.index)
            paths = [[f.cameras[c].image_path for c in sorted(f.cameras)] for f in frames]
            episodes[key] = {f.index: BankFrame(paths[i], paths[max(i - 1, 0)],
                                                list(ego_state_vector(frames[max(i - 1, 0)])))
                             for i, f in enumerate(frames)}
        frame = episodes[key].get(ref.frame_index)
        if frame is None or not frame.paths:
            raise LogError(f"frame {ref.frame_index} not in episode {ref.episode_id}", file=spec["input"], record=e.id,
                           field="source_ref.frame_index")
        out.append(frame)
    return out


def bank_tokens(bank_dir: str | os.PathLike, embedder: FrameEmbedder, experiences: Sequence | None = None,
                batch_size: int = 32) -> np.ndarray:
    """Tokens float32 [N, D], row i for experience i of the bank (default: every record of ``bank.jsonl``)."""
    exps = list(experiences) if experiences is not None else load_experiences(bank_dir)
    sources = bank_frames(bank_dir, exps)
    temporal = embedder.frames == 2
    out = []
    for s in range(0, len(exps), batch_size):
        chunk = list(zip(exps[s:s + batch_size], sources[s:s + batch_size], strict=True))
        for e, _ in chunk:
            if len(e.ego_state) != 9:
                raise LogError(f"ego_state has {len(e.ego_state)} values, expected 9", record=e.id, field="ego_state")
        views = [[_read_rgb(p, e.id) for p in src.paths] for e, src in chunk]
        extra = {}
        if temporal:
            extra = {"prev_views": [[_read_rgb(p, e.id) for p in src.previous_paths] for e, src in chunk],
                     "prev_ego": np.asarray([src.previous_ego for _, src in chunk], np.float32)}
        out.append(embedder.embed_many(views, np.asarray([e.ego_state for e, _ in chunk], np.float32), batch_size,
                                       **extra))
    return np.concatenate(out) if out else np.zeros((0, embedder.dim), np.float32)


def write_bank_tokens(bank_dir: str | os.PathLike, encoder_run: str | os.PathLike, out_file: str | os.PathLike) -> dict:
    """Embed every record of ``bank_dir`` with ``encoder_run`` and write ``out_file`` (.npy, atomically)."""
    tokens = bank_tokens(bank_dir, FrameEmbedder.from_folder(encoder_run))
    with atomic_path(out_file) as tmp, open(tmp, "wb") as fh:
        np.save(fh, tokens)
    return {"tokens": str(out_file), "rows": int(tokens.shape[0]), "dim": int(tokens.shape[1])}
