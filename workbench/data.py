"""Load any built dataset folder by path: ``load_dataset_dir(path)`` -> a typed dataset.

Training recipes and evaluation suites name built datasets by path. The folder's ``manifest.json`` says which
builder made it (``instruct`` | ``contrastive`` | ``memory``); the loader checks that every file it lists is
present (with ``verify_hashes=True`` also each sha256) and returns

* :class:`InstructDataset`: ``rows(split)`` (dicts, ``images`` absolute paths), ``hf(split)`` (a
  ``datasets.Dataset`` with decoded images);
* :class:`ContrastiveDataset`: ``rows(split)`` (:class:`ContrastiveRow`: absolute image paths, the 9-value
  ego state, steer, brake_on, episode, split, steer bin, ...), ``arrays(split)`` (numpy columns for a
  training loop), ``hf(split)``;
* :class:`MemoryDataset`: ``bank()`` (the :class:`~workbench.agent.memory.MemoryBank`), ``sft_dir``.

A folder that is not a finished build is rejected with a :class:`~workbench.errors.LogError` naming what is
missing (no such folder, no manifest.json (an unfinished build says so), a key of the manifest, a listed
file). Formats: ``docs/formats.md``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from workbench.agent.memory import MemoryBank
from workbench.builders.contrastive import resolved_table
from workbench.builders.instruct import load_instruct_dataset
from workbench.builders.manifest import read_manifest, verify_files
from workbench.errors import LogError

__all__ = ["BuiltDataset", "ContrastiveDataset", "ContrastiveRow", "InstructDataset", "MemoryDataset",
           "load_dataset_dir"]


class BuiltDataset:
    """A finished builder output: its folder (absolute), manifest, splits and row counts."""

    builder = ""

    def __init__(self, root: str | os.PathLike, manifest: dict):
        self.root = Path(root).resolve()
        self.manifest = manifest

    @property
    def splits(self) -> list[str]:
        return list(self.manifest["splits"])

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.manifest["counts"])

    @property
    def config(self) -> dict:
        return dict(self.manifest["config"])

    def _check_split(self, split: str) -> None:
        if split not in self.manifest["splits"]:
            raise LogError(f"no split {split!r} (splits: {self.splits})", file=str(self.root / "manifest.json"),
                           field="splits")

    def verify(self, hashes: bool = False) -> None:
        """Every file of the manifest is present (and unchanged, with ``hashes``)."""
        verify_files(self.root, self.manifest, hashes=hashes)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r}, counts={self.counts})"


class InstructDataset(BuiltDataset):
    """``build instruct`` output: messages + images rows (``workbench.builders.instruct``)."""

    builder = "instruct"

    def rows(self, split: str = "train") -> Iterator[dict]:
        """Rows of ``split`` as written (see docs/formats.md) with ``images`` resolved to absolute paths."""
        self._check_split(split)
        with open(self.root / self.manifest["splits"][split]) as fh:
            for line in fh:
                row = json.loads(line)
                row["images"] = [str(self.root / p) for p in row["images"]]
                yield row

    def hf(self, split: str = "train", decode_images: bool = True) -> Any:
        """A ``datasets.Dataset`` (images cast to ``List(Image())`` when ``decode_images``)."""
        self._check_split(split)
        return load_instruct_dataset(self.root, split, decode_images=decode_images)


@dataclass(frozen=True)
class ContrastiveRow:
    """One frame of a contrastive set (units: m/s, normalised steer in [-1, 1] positive right, µs)."""

    id: str
    images: tuple[str, ...]  # absolute paths, one per camera
    cameras: tuple[str, ...]
    ego_state: tuple[float, ...]  # 9 values: command one-hot (6), vx, vy, speed (m/s)
    steer: float
    brake_on: bool
    brake: float
    throttle: float
    speed_mps: float
    meta_action: str
    episode_id: str
    frame_index: int
    timestamp_us: int
    dataset: str
    source: str
    split: str
    steer_bin: int
    weight: float


_ROW_FIELDS = tuple(f.name for f in fields(ContrastiveRow))


class ContrastiveDataset(BuiltDataset):
    """``build contrastive`` output: one record per frame for the scene encoder's ACT/ACC spaces."""

    builder = "contrastive"

    def __init__(self, root: str | os.PathLike, manifest: dict, image_roots: dict[str, str] | None = None):
        super().__init__(root, manifest)
        self.image_roots = dict(image_roots or {})
        info = manifest.get("info", {})
        if info.get("images") == "reference":
            roots = {**info.get("image_roots", {}), **self.image_roots}
            for ds, root_dir in roots.items():
                if not Path(root_dir).is_dir():
                    raise LogError(f"images=reference and the image root of dataset {ds!r} is gone; pass "
                                   f"image_roots={{{ds!r}: NEW_PATH}} where its logs are now", file=root_dir,
                                   field=f"info.image_roots.{ds}")

    @property
    def images_mode(self) -> str:
        return self.manifest.get("info", {}).get("images", "copy")

    @property
    def sigma_act(self) -> float:
        return float(self.manifest["config"]["sigma_act"])

    def table(self, split: str = "train") -> Any:
        """The split as a ``pyarrow.Table`` with absolute image paths."""
        self._check_split(split)
        return resolved_table(self.root, split, self.image_roots)

    def rows(self, split: str = "train") -> list[ContrastiveRow]:
        out = []
        for r in self.table(split).to_pylist():
            d = {k: r[k] for k in _ROW_FIELDS}
            d.update(images=tuple(r["images"]), cameras=tuple(r["cameras"]), ego_state=tuple(r["ego_state"]))
            out.append(ContrastiveRow(**d))
        return out

    def arrays(self, split: str = "train") -> dict[str, np.ndarray]:
        """Numpy columns: ``ego_state`` float32 [N, 9], ``steer``/``weight`` float32 [N], ``brake_on`` bool [N],
        ``steer_bin`` int64 [N], ``episode_id``/``dataset``/``id`` object [N], ``images`` object [N, cameras]."""
        t = self.table(split)
        col = t.column
        n = t.num_rows
        return {
            "ego_state": np.asarray(col("ego_state").to_pylist(), dtype=np.float32).reshape(n, -1),
            "steer": col("steer").to_numpy().astype(np.float32), "weight": col("weight").to_numpy().astype(np.float32),
            "brake_on": np.asarray(col("brake_on").to_pylist(), dtype=bool),
            "steer_bin": col("steer_bin").to_numpy().astype(np.int64),
            "episode_id": np.asarray(col("episode_id").to_pylist(), dtype=object),
            "dataset": np.asarray(col("dataset").to_pylist(), dtype=object),
            "id": np.asarray(col("id").to_pylist(), dtype=object),
            "images": np.asarray(col("images").to_pylist(), dtype=object).reshape(n, -1),
        }

    def hf(self, split: str = "train") -> Any:
        import datasets

        return datasets.Dataset(self.table(split))


class MemoryDataset(BuiltDataset):
    """``build memory`` output: the fast system's memory bank (+ SFT examples, reflection prompts)."""

    builder = "memory"

    def bank(self) -> Any:
        return MemoryBank.load(self.root)

    @property
    def sft_dir(self) -> Path | None:
        return self.root / "sft" if self.manifest.get("info", {}).get("sft") else None

    @property
    def reflection_file(self) -> Path | None:
        return self.root / "reflection" / "prompts.jsonl" if self.manifest.get("info", {}).get("reflection") else None


_TYPES: dict[str, type[BuiltDataset]] = {c.builder: c for c in (InstructDataset, ContrastiveDataset, MemoryDataset)}


def parse_data_ref(ref: str | os.PathLike, default_split: str) -> tuple[str, str]:
    """``"DIR:split"`` or ``"DIR"`` -> (dir, split): how every command names one split of a built dataset."""
    head, sep, tail = str(ref).rpartition(":")
    if sep and tail and "/" not in tail and head:
        return head, tail
    return str(ref), default_split


def load_dataset_dir(path: str | os.PathLike, *, verify_hashes: bool = False,
                     image_roots: dict[str, str] | None = None) -> InstructDataset | ContrastiveDataset | MemoryDataset:
    """The typed dataset of a built folder (see the module docstring).

    ``verify_hashes``: also check every file's sha256 (reads everything; presence and sizes are always
    checked). ``image_roots``: contrastive sets built with ``images=reference`` whose source logs moved:
    ``{dataset name: new root}``.
    """
    manifest = read_manifest(path)
    verify_files(path, manifest, hashes=verify_hashes)
    cls = _TYPES[manifest["builder"]]
    if cls is ContrastiveDataset:
        return ContrastiveDataset(path, manifest, image_roots)
    if image_roots:
        raise LogError(f"image_roots applies to contrastive sets, this is a {manifest['builder']} dataset",
                       file=str(path))
    return cls(path, manifest)
