"""Contrastive frames for the scene encoder: rows, decoded images, label-preserving augmentation, sampling.

Everything that reads a built contrastive set goes through :func:`load_contrastive_split` (one place to point
at a new dataset layout). Images are decoded once, resized to a square of ``size_px`` and kept as uint8.

Augmentations never change a label unless they change it consistently: colour jitter (brightness, contrast,
saturation) and small random crops keep steer and brake; a horizontal flip mirrors the scene, so it negates
steer and swaps LEFT/RIGHT and CHANGE_LANE_LEFT/RIGHT in the ego vector and negates its lateral velocity.
"""

from __future__ import annotations

import math
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from workbench.agent.positives import SIGMA_ACT, decision_codes, mirror_decision_codes
from workbench.data import ContrastiveDataset, load_dataset_dir
from workbench.errors import ConfigError
from workbench.models.encoder_io import (
    EGO_VY,
)

#: Ego-vector index pairs a mirror image swaps (EGO_STATE_LAYOUT: LEFT, RIGHT, STRAIGHT, LANE_FOLLOW,
#: CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, vx, vy, speed) and the lateral velocity it negates.
EGO_MIRROR_SWAPS = ((0, 1), (4, 5))


@dataclass
class FrameRows:
    """Columns of one split of a contrastive set (row i of every field is the same frame)."""

    ids: list[str]
    images: list[list[str]]  # absolute paths, one per camera
    ego: np.ndarray  # float32 [N, 9]
    steer: np.ndarray  # float32 [N], normalised [-1, 1], positive right
    brake_on: np.ndarray  # bool [N]
    groups: list[str]  # "dataset/episode_id": retrieval never crosses into the query's own group
    weight: np.ndarray  # float32 [N] sampling weight (mean 1)
    frame_index: np.ndarray  # int [N]
    dataset_dir: str
    split: str
    sigma_act: float = SIGMA_ACT  # the set's ACT positive bound (its manifest's), steer in [-1, 1]
    # int64 [N] codes of the memory bank's decision S (positives.decision_codes; -1 = unknown); None: the set
    # has no decision column (built before it had one), or every row's is unknown
    decision: np.ndarray | None = None

    @property
    def has_decisions(self) -> bool:
        return self.decision is not None and bool((self.decision >= 0).any())

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def prev_index(self) -> np.ndarray:
        """Row of each row's previous record in its episode (by ``frame_index``; itself for an episode's first
        record): the earlier frame a ``model.frames=2`` encoder sees. The builder keeps whole episodes in one
        split, so the previous record is in the same table (at stride s it is s frames earlier)."""
        order = sorted(range(len(self)), key=lambda i: (self.groups[i], int(self.frame_index[i])))
        prev = np.arange(len(self))
        for a, b in zip(order[:-1], order[1:]):
            if self.groups[a] == self.groups[b]:
                prev[b] = a
        return prev

    def subset(self, idx: np.ndarray) -> FrameRows:
        idx = np.asarray(idx, dtype=int)
        return FrameRows([self.ids[i] for i in idx], [self.images[i] for i in idx], self.ego[idx], self.steer[idx],
                         self.brake_on[idx], [self.groups[i] for i in idx], self.weight[idx],
                         self.frame_index[idx], self.dataset_dir, self.split, self.sigma_act,
                         None if self.decision is None else self.decision[idx])


def load_contrastive_split(dataset_dir: str | os.PathLike, split: str, *, check_hashes: bool = True) -> FrameRows:
    """One split of a contrastive set (``workbench build contrastive`` output), read through the one loader
    of built datasets (``workbench.data.load_dataset_dir``: every file checked against the manifest, by sha256
    with ``check_hashes``; image paths made absolute)."""
    root = Path(dataset_dir)
    ds = load_dataset_dir(root, verify_hashes=check_hashes)
    if not isinstance(ds, ContrastiveDataset):
        raise ConfigError(f"{root}: a {ds.builder!r} dataset, not a contrastive set (workbench build contrastive)")
    if split not in ds.splits:
        raise ConfigError(f"{root}: no split {split!r}; it has {ds.splits}")
    cols = ds.arrays(split)
    n = len(cols["id"])
    if n == 0:
        raise ConfigError(f"{root}: split {split!r} has no records")
    table = ds.table(split)
    frame_index = (table.column("frame_index").to_numpy().astype(np.int64) if "frame_index" in table.column_names
                   else np.arange(n, dtype=np.int64))
    decision = decision_codes(table.column("decision").to_pylist()) if "decision" in table.column_names else None
    if decision is not None and not (decision >= 0).any():
        decision = None  # a jsonl set of an older builder reads the missing column as nulls
    return FrameRows(
        ids=list(cols["id"]), images=[list(ims) for ims in cols["images"]], ego=cols["ego_state"],
        steer=cols["steer"], brake_on=cols["brake_on"],
        groups=[f"{d}/{e}" for d, e in zip(cols["dataset"], cols["episode_id"])],
        weight=cols["weight"], frame_index=frame_index,
        dataset_dir=str(root), split=split, sigma_act=ds.sigma_act, decision=decision)


def decode_images(rows: FrameRows, size_px: int, progress: bool = False) -> torch.Tensor:
    """uint8 [N, V, 3, size, size]: every camera image of every row, decoded and squashed to a square."""
    import cv2
    from tqdm import tqdm

    views = {len(p) for p in rows.images}
    if len(views) != 1:
        raise ConfigError(f"{rows.dataset_dir}/{rows.split}: rows have different camera counts {sorted(views)}")
    out = np.zeros((len(rows), views.pop(), 3, size_px, size_px), dtype=np.uint8)
    for i, paths in enumerate(tqdm(rows.images, desc="decode", unit="frame", disable=not progress)):
        for v, p in enumerate(paths):
            im = cv2.imread(p, cv2.IMREAD_COLOR)
            if im is None:
                raise ConfigError(f"{p}: image missing or undecodable (record {rows.ids[i]}, field images)")
            im = cv2.resize(im, (size_px, size_px), interpolation=cv2.INTER_AREA)
            out[i, v] = im[:, :, ::-1].transpose(2, 0, 1)
    return torch.from_numpy(out)


@dataclass
class AugmentConfig:
    crop_margin: float = 0.1  # frames are stored (1 + margin) x the input size and cropped back at random
    brightness: float = 0.3  # factors drawn from [1 - x, 1 + x]
    contrast: float = 0.3
    saturation: float = 0.3
    flip_prob: float = 0.5  # horizontal mirror with steer negation and left/right command swap

    def validate(self) -> None:
        if not 0.0 <= self.flip_prob <= 1.0 or self.crop_margin < 0:
            raise ConfigError("augment.flip_prob must be in [0, 1] and augment.crop_margin >= 0")


def mirror_ego(ego: torch.Tensor) -> torch.Tensor:
    """Mirror ego vectors [B, 9] (or [B, 9 + 3k]: velocity changes appended, see :func:`temporal_ego`):
    swap the left/right commands, negate every lateral velocity (change)."""
    out = ego.clone()
    for a, b in EGO_MIRROR_SWAPS:
        out[:, a], out[:, b] = ego[:, b], ego[:, a]
    out[:, EGO_VY::3] = -ego[:, EGO_VY::3]
    return out


def augment(images: torch.Tensor, ego: torch.Tensor, steer: torch.Tensor, size: int, cfg: AugmentConfig,
            gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One random view of a batch: uint8 [B, V, 3 * F, S0, S0] -> float [B, V, 3 * F, size, size] in [0, 1],
    with the ego state and steer of that view (a mirrored view negates steer). Brake labels never change. The
    F stacked frames of a sample share its crop, colour factors and flip."""
    x, ego, steer, _ = augment_view(images, ego, steer, size, cfg, gen)
    return x, ego, steer


def augment_decisions(decision: torch.Tensor, flip: torch.Tensor) -> torch.Tensor:
    """Decision codes of a view: a mirrored frame changes lanes the other way (LCL <-> LCR)."""
    return torch.where(flip, mirror_decision_codes(decision), decision)


def augment_view(images: torch.Tensor, ego: torch.Tensor, steer: torch.Tensor, size: int, cfg: AugmentConfig,
                 gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`augment`, also returning which samples were mirrored (bool [B]), for labels it must follow
    (:func:`augment_decisions`); the same random draws as :func:`augment`."""
    b, v, c = images.shape[:3]
    images = images.reshape(b, v * (c // 3), 3, *images.shape[3:])
    b, _, _, h, w = images.shape
    top = torch.randint(0, h - size + 1, (b,), generator=gen)
    left = torch.randint(0, w - size + 1, (b,), generator=gen)
    # One gather for all crops: per-sample slicing + stack of strided uint8 views is ~30x slower on CPU.
    r = torch.arange(size)
    rows, cols = (top[:, None] + r)[:, :, None], (left[:, None] + r)[:, None, :]
    x = images[torch.arange(b)[:, None, None], :, :, rows, cols].permute(0, 3, 4, 1, 2).float() / 255

    def factor(amount: float) -> torch.Tensor:
        return (1.0 + (torch.rand(b, generator=gen) * 2 - 1) * amount).view(b, 1, 1, 1, 1)

    x = x * factor(cfg.brightness)
    mean = x.mean(dim=(2, 3, 4), keepdim=True)
    x = (x - mean) * factor(cfg.contrast) + mean
    grey = (0.299 * x[:, :, 0:1] + 0.587 * x[:, :, 1:2] + 0.114 * x[:, :, 2:3])
    x = (x - grey) * factor(cfg.saturation) + grey
    x = x.clamp(0.0, 1.0)
    flip = torch.rand(b, generator=gen) < cfg.flip_prob
    if flip.any():
        x[flip] = x[flip].flip(-1)
        ego = torch.where(flip[:, None], mirror_ego(ego), ego)
        steer = torch.where(flip, -steer, steer)
    return x.reshape(b, v, c, size, size), ego, steer, flip


def holdout_mask(groups: list[str], fraction: float) -> np.ndarray:
    """Bool [N]: rows whose episode is held out of training, the round(fraction x episodes) episodes that come
    first in CRC32 order of their names (the same on every seed, machine and row order); at least one episode
    is held out and one kept."""
    names = sorted(set(groups), key=lambda g: (zlib.crc32(g.encode()), g))
    if len(names) < 2:
        raise ConfigError(f"data.holdout_episodes: the training split has {len(names)} episode(s); need >= 2")
    held = set(names[:min(max(1, round(fraction * len(names))), len(names) - 1)])
    return np.array([g in held for g in groups], dtype=bool)


def near_duplicate_mask(rows: FrameRows, steer_tol: float = 1e-3, ego_tol: float = 0.05) -> np.ndarray:
    """Bool [N]: rows that repeat their episode's previous record (``FrameRows.prev_index``): steer within
    ``steer_tol``, the same brake state and decision, every ego value within ``ego_tol`` (the builder's
    ``near_duplicate_*`` rule). A long stretch of standing or cruising otherwise weighs as many samples as it
    has frames."""
    prev = rows.prev_index
    other = prev != np.arange(len(rows))
    same = (np.abs(rows.steer - rows.steer[prev]) < steer_tol) & (rows.brake_on == rows.brake_on[prev])
    same &= np.abs(rows.ego - rows.ego[prev]).max(axis=1) < ego_tol
    if rows.decision is not None:
        same &= rows.decision == rows.decision[prev]
    return other & same


def epoch_order(n: int, weights: np.ndarray | None, seed: int, epoch: int) -> torch.Tensor:
    """The sample order of one epoch, a function of (seed, epoch) alone, so a resumed run replays it:
    a permutation, or ``n`` weighted draws with replacement (class-balanced sampling)."""
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    if weights is None:
        return torch.randperm(n, generator=g)
    return torch.multinomial(torch.as_tensor(weights, dtype=torch.float64), n, replacement=True, generator=g)


def rank_batches(order: torch.Tensor, batch_size: int, rank: int, world_size: int) -> list[torch.Tensor]:
    """This rank's batches of an epoch (every rank gets the same number; the last batch may be short)."""
    per_rank = math.ceil(len(order) / world_size)
    mine = order[rank::world_size]
    if len(mine) < per_rank:  # pad by wrapping around, like DistributedSampler, so no rank gets an empty batch
        mine = torch.cat([mine, order[: per_rank - len(mine)]])
    n_batches = math.ceil(per_rank / batch_size)
    return [mine[i * batch_size:(i + 1) * batch_size] for i in range(n_batches)]
