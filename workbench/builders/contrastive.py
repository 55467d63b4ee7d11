"""Contrastive ACT/ACC sets for the scene encoder: one record per frame, split by episode/scene.

``workbench build contrastive --spec datasets/X.yaml --out DIR [key=value ...]`` writes::

    DIR/
      train.parquet, val.parquet   one record per frame (or .jsonl with format=jsonl)
      images/DATASET/EPISODE/CAMERA/FRAME.jpg   the frames at the training resolution (images=copy, default)
      stats.json                   label histograms, positive fractions, chance-level P@1, near-duplicates, warnings
      config.yaml                  the resolved ContrastiveConfig + the input specs
      README.md                    dataset card
      manifest.json                builder, config, sources, counts, image mode/roots, sha256 of every file (last)
      work/                        the sharded, resumable build (per-episode shards + .done markers)

Load it with ``workbench.data.load_dataset_dir(DIR)`` (or :func:`load_contrastive`); every format is in
``docs/formats.md``. A record (all units in the field names or below):

``id`` ``"<dataset>/<episode>/<frame index>"``; ``images`` paths relative to the folder (``images=copy``) or
to the dataset's image root recorded in the manifest (``images=reference``), one per camera in ``cameras``
(the front camera by default); ``ego_state`` the 9-value ``ego_state_vector`` (``EGO_STATE_LAYOUT``);
``steer`` normalised [-1, 1] (positive right); ``brake_on`` bool; ``brake`` / ``throttle`` in [0, 1];
``speed_mps``; ``meta_action`` (``labels.meta_action_from_trajectory``); ``episode_id``, ``frame_index``,
``timestamp_us``; ``dataset`` (spec name), ``source`` (reader source: carla, nuscenes, ...); ``split``;
``steer_bin``; ``weight`` a sampling weight (class balancing x per-dataset mixing, mean 1 per split);
``decision`` the analytic teacher's meta-action (the memory bank's S of the same frame id, ``workbench build
memory`` with its defaults; null where the teacher fails, or for every row with ``decisions=false``).

Splits come from each spec's ``split`` (by episode: 70/30 by a stable hash with the default
``split.mode: fraction, val_fraction: 0.3``; nuScenes specs should use ``split.mode: source`` for the
official train/val scene split). Positive rules live in :mod:`workbench.agent.positives`.

Episodes are built in shards (``shard_size`` episodes each; ``workers`` processes; ``Tasks`` for a cluster
job array), then merged: weights and statistics need every record, so they are computed at the merge.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from workbench.agent.labels import LabelConfig
from workbench.agent.positives import SIGMA_ACT, steer_bin
from workbench.builders.contrastive_records import FRONT_CAMERAS as FRONT_CAMERAS
from workbench.builders.contrastive_records import IMAGES_DIR as IMAGES_DIR
from workbench.builders.contrastive_records import ContrastiveProcessor as ContrastiveProcessor
from workbench.builders.contrastive_records import _safe as _safe
from workbench.builders.contrastive_records import pick_cameras as pick_cameras
from workbench.builders.contrastive_stats import render_card, split_stats
from workbench.builders.manifest import (
    MANIFEST_FILE,
    fingerprint,
    item_ids_digest,
    read_manifest,
    settings_without,
    write_manifest,
)
from workbench.builders.shards import Tasks, WorkItem, run_shards
from workbench.config import check, save_config, to_dict
from workbench.errors import ConfigError
from workbench.fileio import atomic_path, output_lock, write_bytes_atomic, write_jsonl_atomic
from workbench.logs.check import valid_episodes
from workbench.logs.spec import DatasetSpec

log = logging.getLogger(__name__)

__all__ = ["ContrastiveConfig", "build_contrastive", "load_contrastive", "pick_cameras", "steer_bin"]

Format = Literal["parquet", "jsonl"]
ImageMode = Literal["copy", "reference"]
ResizeMode = Literal["square", "longest"]
ImageExt = Literal[".jpg", ".jpeg", ".png"]
FORMATS = get_args(Format)
WORK_DIR = "work"
#: What the ``decision`` column holds (the manifest's ``info.decision.source``).
DECISION_SOURCE = "analytic teacher, workbench build memory defaults (the bank's S of the same frame id)"


@dataclass
class ContrastiveConfig:
    """Options of the contrastive-set builder."""

    cameras: list[str] | None = None  # None: the front camera (FRONT_CAMERAS, a name with "front", a lone camera)
    stride: int = 1  # keep every stride-th frame of each episode
    sigma_act: float = SIGMA_ACT  # ACT positive threshold on |Δsteer| (normalised steer)
    steer_bins: int = 20  # equal-width bins over [-1, 1] for the histogram and balancing
    balance: bool = True  # class-balanced sampling weights over (steer bin, brake_on)
    balance_power: float = 1.0  # weight ∝ frequency^-power (1: fully balanced, 0.5: square root)
    max_balance_weight: float = 20.0  # clip of a balancing weight relative to the mean
    # Mixing: spec name -> share of the sampling mass (unnamed datasets: 1); empty: mass ∝ dataset size.
    dataset_weights: dict[str, float] = field(default_factory=dict)
    require_images: bool = True  # skip frames without the chosen camera(s) (counted in stats)
    labels: LabelConfig = field(default_factory=LabelConfig)
    format: Format = "parquet"
    # copy: re-encode every image into DIR/images at the training resolution (the folder travels alone);
    # reference: keep paths into the source logs, relative to a per-dataset root recorded in the manifest.
    images: ImageMode = "copy"
    image_size: int = 224  # px of copied images (0: copy the original files unchanged)
    resize_mode: ResizeMode = "square"  # square: image_size x image_size; longest: longest side = image_size (aspect kept)
    image_ext: ImageExt = ".jpg"
    jpeg_quality: int = 90
    workers: int = 1
    shard_size: int = 8  # episodes per shard (the unit of resumption and of a task's work)
    overwrite: bool = False
    stats_max_queries: int = 4096  # queries sampled per split for the all-pairs positive fractions
    stats_sigmas: list[float] = field(default_factory=lambda: [0.02, 0.04, 0.08])  # ACT fractions also at these
    chance_warn_above: float = 0.7  # warn when a space's chance-level P@1 (random retrieval) exceeds this
    near_duplicate_steer: float = 1e-3  # consecutive records closer than this in steer ...
    near_duplicate_ego: float = 0.05  # ... and in every ego-state value, with equal brake_on, are near-duplicates
    # Label each record with the memory bank's decision S (the analytic teacher on the frame's facts, MemoryConfig
    # defaults): what a retrieved memory contributes to the fast system, so the encoder can be trained for it.
    decisions: bool = True
    seed: int = 0

    def validate(self) -> None:
        if self.stride < 1:
            raise ConfigError(f"stride must be >= 1, got {self.stride}")
        if self.sigma_act <= 0:
            raise ConfigError(f"sigma_act must be > 0, got {self.sigma_act}")
        if self.steer_bins < 1:
            raise ConfigError(f"steer_bins must be >= 1, got {self.steer_bins}")
        if self.image_size < 0 or 0 < self.image_size < 16:
            raise ConfigError(f"image_size must be 0 (keep) or >= 16 px, got {self.image_size}")
        if self.workers < 1 or self.shard_size < 1:
            raise ConfigError("workers and shard_size must be >= 1")
        if not 0 < self.chance_warn_above <= 1:
            raise ConfigError(f"chance_warn_above must be in (0, 1], got {self.chance_warn_above}")
        bad = {k: v for k, v in self.dataset_weights.items() if v < 0}
        if bad:
            raise ConfigError(f"dataset_weights must be >= 0, got {bad}")
        self.labels.validate()


def _work_items(specs: list[DatasetSpec]) -> list[WorkItem]:
    items = []
    for spec in specs:
        for ep in valid_episodes(spec.reader()):
            split = spec.split_of(ep)
            items.append(WorkItem(f"{spec.name}/{ep.episode_id}", split, (spec.name, split, ep)))
    return items


def _fingerprint(cfg: ContrastiveConfig, specs: list[DatasetSpec], items: list[WorkItem]) -> str:
    return fingerprint([settings_without(cfg, "workers", "overwrite"), [to_dict(s) for s in specs],
                        item_ids_digest(items)])


def _assign_weights(records: list[dict], cfg: ContrastiveConfig) -> None:
    """Class-balancing x dataset-mixing weights, mean 1 within each split.

    Within a dataset, weight ∝ freq(steer_bin, brake_on)^-balance_power (clipped). A dataset's total mass is
    ∝ its record count when ``dataset_weights`` is empty, else ∝ ``dataset_weights.get(name, 1.0)`` (so
    ``carla=1 nuscenes=1`` samples both equally whatever their sizes, ``carla=3`` alone gives CARLA 3/4 of a
    two-dataset mix). A name that matches no input dataset is an error (a typo would silently do nothing).
    """
    for split in sorted({r["split"] for r in records}):
        rows = [r for r in records if r["split"] == split]
        by_ds: dict[str, list[dict]] = {}
        for r in rows:
            by_ds.setdefault(r["dataset"], []).append(r)
        mass = {ds: (float(cfg.dataset_weights.get(ds, 1.0)) if cfg.dataset_weights else float(len(rs)))
                for ds, rs in by_ds.items()}
        total_mass = sum(mass.values()) or 1.0
        for ds, rs in by_ds.items():
            keys = [(r["steer_bin"], r["brake_on"]) for r in rs]
            if cfg.balance:
                freq = Counter(keys)
                w = np.array([freq[k] ** -cfg.balance_power for k in keys], dtype=np.float64)
                w = np.minimum(w / w.mean(), cfg.max_balance_weight)
            else:
                w = np.ones(len(rs))
            w = w / w.sum() * (mass[ds] / total_mass) * len(rows)
            for r, wi in zip(rs, w, strict=True):
                r["weight"] = float(wi)


def _SCHEMA():  # noqa: N802 - a lazily built constant
    import pyarrow as pa

    return pa.schema([
        ("id", pa.string()), ("images", pa.list_(pa.string())), ("cameras", pa.list_(pa.string())),
        ("ego_state", pa.list_(pa.float32())), ("steer", pa.float32()), ("brake_on", pa.bool_()),
        ("brake", pa.float32()), ("throttle", pa.float32()), ("speed_mps", pa.float32()),
        ("meta_action", pa.string()), ("episode_id", pa.string()), ("frame_index", pa.int64()),
        ("timestamp_us", pa.int64()), ("dataset", pa.string()), ("source", pa.string()), ("split", pa.string()),
        ("steer_bin", pa.int32()), ("weight", pa.float32()), ("decision", pa.string()),
    ])


def _write_rows(rows: list[dict], path: Path, fmt: str) -> None:
    if fmt == "jsonl":
        write_jsonl_atomic(path, rows, compact=True)
        return
    import pyarrow as pa
    import pyarrow.parquet as pq

    with atomic_path(path) as tmp:
        pq.write_table(pa.Table.from_pylist(rows, schema=_SCHEMA()), tmp)


def _image_roots(records: list[dict]) -> dict[str, str]:
    """images=reference: per dataset, the deepest folder holding all its images (rows become relative to it)."""
    roots: dict[str, str] = {}
    for ds in dict.fromkeys(r["dataset"] for r in records):
        dirs = {os.path.dirname(p) for r in records if r["dataset"] == ds for p in r["images"]}
        if dirs:
            roots[ds] = os.path.commonpath(sorted(dirs))
    for r in records:
        if r["images"]:
            r["images"] = [Path(os.path.relpath(p, roots[r["dataset"]])).as_posix() for p in r["images"]]
    return roots


def _check_output(out: Path, cfg: ContrastiveConfig, tasks: Tasks) -> None:
    """Resume only a contrastive build; replace a finished one only with overwrite; never touch other folders."""
    if not out.exists() or not any(out.iterdir()):
        return
    ours = (out / WORK_DIR).is_dir() or (out / MANIFEST_FILE).exists()
    if not ours:
        raise ConfigError(f"{out} already exists, is not empty and is not a contrastive build; use a new folder")
    if cfg.overwrite:
        tasks.check_overwrite(True)
        shutil.rmtree(out)
    elif (out / MANIFEST_FILE).exists() and not tasks.finalize_only:
        raise ConfigError(f"{out} already holds a finished contrastive set; pass overwrite=true to replace it")


def _read_merged(work: Path, splits: list[str]) -> list[dict]:
    records = []
    for split in splits:
        with open(work / f"{split}.jsonl") as fh:
            records.extend(json.loads(line) for line in fh)
    return records


def _finalize(out: Path, specs: list[DatasetSpec], cfg: ContrastiveConfig, index: dict) -> dict:
    names = [s.name for s in specs]
    skipped = {k.removeprefix("skipped_"): v for k, v in index["counters"].items() if k.startswith("skipped_")}
    records = _read_merged(out / WORK_DIR, list(index["splits"]))
    if not records:
        shutil.rmtree(out)  # nothing but build state: leave no half-made folder behind
        raise ConfigError(f"build contrastive: no usable frame in {names} (skipped: {skipped})")
    _assign_weights(records, cfg)
    roots = _image_roots(records) if cfg.images == "reference" else {}
    rng = np.random.default_rng(cfg.seed)
    stats: dict[str, Any] = {"datasets": names, "skipped_frames": skipped, "splits": {}}
    by_split = {s: [r for r in records if r["split"] == s] for s in sorted({r["split"] for r in records})}
    for split, rows in by_split.items():
        _write_rows(rows, out / f"{split}.{cfg.format}", cfg.format)
        stats["splits"][split] = split_stats(rows, cfg, rng, by_split.get("train"))
    stats["warnings"] = [f"{s}: {w}" for s, st in stats["splits"].items() for w in st["warnings"]]
    for w in stats["warnings"]:
        log.warning(w)
    write_bytes_atomic(out / "stats.json", json.dumps(stats, indent=1).encode())
    save_config({"contrastive": to_dict(cfg), "specs": [to_dict(s) for s in specs]}, out / "config.yaml")
    write_bytes_atomic(out / "README.md", render_card(out.name, names, cfg, stats).encode())
    write_manifest(out, builder="contrastive", config=cfg, specs=specs,
                   counts={s: len(rows) for s, rows in by_split.items()},
                   splits={s: f"{s}.{cfg.format}" for s in by_split},
                   info={"images": cfg.images, "image_roots": roots, "cameras": cfg.cameras,
                         "sigma_act": cfg.sigma_act, "skipped_frames": skipped,
                         "decision": {"source": DECISION_SOURCE if cfg.decisions else None,
                                      "histogram": {s: st["decision"] for s, st in stats["splits"].items()}}})
    return {"complete": True, **stats}


def build_contrastive(specs: list[DatasetSpec], out_dir: str | os.PathLike, cfg: ContrastiveConfig | None = None,
                      *, tasks: Tasks | None = None, progress: bool = True) -> dict:
    """Build the contrastive set of ``specs`` (one or more datasets, mixed) into ``out_dir``; returns stats.

    Resumable (a rerun with the same arguments redoes only unfinished shards); ``tasks`` builds one task's
    shards of a job array (the last task to finish, or ``Tasks(finalize_only=True)``, merges), and then
    returns that task's status (``complete: False``). A finished folder (``manifest.json``) is only
    replaced with ``cfg.overwrite``.
    """
    tasks = tasks or Tasks()
    with output_lock(out_dir, tasks.num_tasks, tasks.task_index, tasks.finalize_only):
        return _build(specs, Path(out_dir), check(cfg or ContrastiveConfig()), tasks, progress)


def _build(specs: list[DatasetSpec], out: Path, cfg: ContrastiveConfig, tasks: Tasks, progress: bool) -> dict:
    if not specs:
        raise ConfigError("build contrastive: no input dataset")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"build contrastive: dataset names must be unique, got {names}")
    unknown = sorted(set(cfg.dataset_weights) - set(names))
    if unknown:
        raise ConfigError(f"dataset_weights name unknown dataset(s) {unknown}; the inputs are {names}")
    _check_output(out, cfg, tasks)
    for spec in specs:
        if spec.source == "nuscenes" and spec.split.mode != "source":
            log.warning("%s: nuScenes input split by %r; the paper uses the official train/val scenes "
                        "(split.mode=source)", spec.name, spec.split.mode)
    items = _work_items(specs)
    if not items:
        raise ConfigError(f"build contrastive: no episode in {names}")
    index = run_shards(out / WORK_DIR, items, ContrastiveProcessor(cfg, str(out)), tasks=tasks,
                       fingerprint=_fingerprint(cfg, specs, items), shard_size=cfg.shard_size,
                       workers=cfg.workers, progress=progress, desc="build contrastive")
    if not index["complete"]:
        return index  # this task's status; another process merges
    return _finalize(out, specs, cfg, index)


def load_contrastive(out_dir: str | os.PathLike, split: str = "train", image_roots: dict[str, str] | None = None):
    """A built split as an in-memory ``datasets.Dataset`` with absolute image paths (see ``workbench.data``)."""
    import datasets

    return datasets.Dataset(resolved_table(out_dir, split, image_roots))


def resolved_table(out_dir: str | os.PathLike, split: str, image_roots: dict[str, str] | None = None) -> Any:
    """One split as a ``pyarrow.Table`` with ``images`` resolved to absolute paths: against the folder
    (images=copy) or the per-dataset roots (images=reference; ``image_roots`` overrides the manifest's, for
    source logs that moved)."""
    import pyarrow as pa

    out = Path(out_dir).resolve()
    info = read_manifest(out).get("info", {})
    roots = {**info.get("image_roots", {}), **(image_roots or {})} if info.get("images") == "reference" else None
    if (out / f"{split}.parquet").exists():
        import pyarrow.parquet as pq

        table = pq.read_table(out / f"{split}.parquet")
    elif (out / f"{split}.jsonl").exists():
        with open(out / f"{split}.jsonl") as fh:
            table = pa.Table.from_pylist([json.loads(line) for line in fh if line.strip()], schema=_SCHEMA())
    else:
        have = sorted(p.stem for p in out.glob("*.parquet")) + sorted(p.stem for p in out.glob("*.jsonl"))
        raise ConfigError(f"{out}: no {split}.parquet or {split}.jsonl (splits here: {have})")
    datasets_col, images = table.column("dataset").to_pylist(), table.column("images").to_pylist()
    resolved = [[str((out if roots is None else Path(roots.get(ds, out))) / p) for p in paths]
                for ds, paths in zip(datasets_col, images, strict=True)]
    return table.set_column(table.schema.get_field_index("images"), "images", pa.array(resolved, pa.list_(pa.string())))
