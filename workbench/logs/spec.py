"""Dataset specs (``datasets/*.yaml``): which reader, which paths, which cameras, how to split.

```yaml
name: nuscenes-mini
source: nuscenes            # nuscenes | lyft | carla | drivelm | native
input: samples/nuscenes     # relative to this YAML file
cameras: [CAM_FRONT]        # omit for every camera of the source
options: {version: v1.0-mini, can_bus_root: samples/can_bus}   # the reader's Options dataclass
split:
  mode: source              # source (the source's own split) | lists | fraction
  val_fraction: 0.3         # mode fraction: by a stable hash of the episode id
  train: []                 # mode lists: episode ids
  val: []
```

Splitting is always by episode/scene, so no frame of a validation scene ever lands in training.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from workbench.config import deep_merge, from_dict, load_yaml, parse_overrides
from workbench.errors import ConfigError
from workbench.logs.base import LogReader, open_reader
from workbench.logs.schema import Episode

SplitMode = Literal["source", "lists", "fraction"]
SPLIT_MODES = get_args(SplitMode)


@dataclass
class SplitSpec:
    mode: SplitMode = "fraction"
    val_fraction: float = 0.3
    seed: int = 0
    train: list[str] = field(default_factory=list)
    val: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if not 0.0 <= self.val_fraction <= 1.0:
            raise ConfigError(f"split.val_fraction {self.val_fraction} is outside [0, 1]")
        both = set(self.train) & set(self.val)
        if both:
            raise ConfigError(f"split: episode(s) {sorted(both)[:5]} are in both train and val")


@dataclass
class DatasetSpec:
    name: str
    source: str
    input: str
    cameras: list[str] | None = None
    options: dict[str, Any] = field(default_factory=dict)
    split: SplitSpec = field(default_factory=SplitSpec)
    spec_path: str | None = None  # set by load_spec; relative paths resolve against its folder

    def resolve(self, path: str) -> Path:
        p = Path(os.path.expanduser(path))
        if not p.is_absolute() and self.spec_path:
            p = Path(self.spec_path).parent / p
        return p

    def reader(self) -> LogReader:
        cls_options = dict(self.options)
        # Path-valued options (keys ending in _root/_path/_dir) resolve against the spec file too.
        for k, v in list(cls_options.items()):
            if isinstance(v, str) and k.endswith(("_root", "_path", "_dir", "_file")):
                cls_options[k] = str(self.resolve(v))
        return open_reader(self.source, self.resolve(self.input), cameras=self.cameras, options=cls_options)

    def split_of(self, episode: Episode | str, source_split: str | None = None) -> str:
        """``train`` or ``val`` for an episode, by the spec's split mode."""
        episode_id = episode if isinstance(episode, str) else episode.episode_id
        if source_split is None and isinstance(episode, Episode):
            source_split = episode.split
        return split_episode(episode_id, self.split, source_split)

    def iter_episodes(self, split: str | None = None) -> Iterator[Episode]:
        for ep in self.reader().iter_episodes():
            if split is None or self.split_of(ep) == split:
                yield ep


def split_episode(episode_id: str, split: SplitSpec, source_split: str | None = None) -> str:
    if split.mode == "lists":
        if episode_id in split.train:
            return "train"
        if episode_id in split.val:
            return "val"
        return "unassigned"
    if split.mode == "source":
        if source_split is None:
            raise ConfigError(f"split.mode 'source' but episode {episode_id!r} has no source split")
        return "val" if source_split in ("val", "validation", "test") else "train"
    # A stable hash, not Python's salted hash(): the same episode lands in the same split on every machine.
    digest = hashlib.sha256(f"{split.seed}:{episode_id}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2**64
    return "val" if u < split.val_fraction else "train"


def load_spec(path: str | os.PathLike, overrides: list[str] | None = None) -> DatasetSpec:
    data = deep_merge(load_yaml(path), parse_overrides(overrides))
    spec = from_dict(DatasetSpec, data, str(path))
    spec.spec_path = str(Path(path).resolve())
    return spec


def adhoc_spec(source: str, input_path: str, cameras: list[str] | None = None,
               overrides: list[str] | None = None) -> DatasetSpec:
    """The spec behind ``--source X --input PATH [key=value ...]`` (overrides go to the reader's options
    unless they name a spec key such as ``split.val_fraction``)."""
    over = parse_overrides(overrides)
    top = {k: over.pop(k) for k in list(over) if k in ("split", "name", "cameras")}
    nested = over.pop("options", None) or {}
    options = deep_merge(over, nested)  # `options.K=V` and a bare `K=V` alike
    data = deep_merge({"name": Path(input_path).name or "adhoc", "source": source, "input": str(input_path),
                       "cameras": cameras, "options": options}, top)
    return from_dict(DatasetSpec, data, "command line")
