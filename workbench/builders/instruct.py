"""Instruction data for the VLM: summary + elaboration of the critical objects, from every source, and DriveLM QA.

``build_instruct(spec, out_dir, cfg) -> stats`` reads a dataset spec's episodes and writes::

    OUT/
      train.jsonl, val.jsonl      messages + images rows (LLaMA-Factory / ms-swift convention; only splits
                                  that have samples)
      dataset_info.json           LLaMA-Factory entries ``{name}_{split}`` (sharegpt + tags)
      data/{split}-NNNNN.parquet  the same rows for ``datasets.load_dataset(OUT)`` (images as relative paths)
      images/EPISODE/CAMERA/FRAME.jpg   the (re-encoded, resized) images the rows refer to
      shards/                     per-shard JSONL + ``.done`` markers (resume state)
      stats.json, README.md (the dataset card), config.yaml
      manifest.json               builder, config, sources, counts, sha256 of every file (written last)

Modes (``InstructConfig.mode``)
-------------------------------
* ``multi_view`` (default, every source): one sample per frame with one image per camera of ``cameras``
  (any subset of the frame's views, in that order); ``Summary: …`` + ``Elaboration: …``
  (:mod:`workbench.builders.scene_answer`).
* ``multi_frame``: one sample per frame with a full history of ``num_frames`` frames at ``frame_hz`` from one
  camera (``cameras[0]``, else ``CAM_FRONT``, else the first), the last frame current; summary + per-object
  elaboration (velocity, trend, distance now and its change, box in the last frame).
* ``drivelm_qa``: DriveLM's QA as dialogues, every c-tag a ref + box (:mod:`workbench.builders.drivelm_qa`).

Planning (:func:`plan_items`) drops clips whose images are byte-identical to an earlier clip's
(``duplicate_clips``, sha256 of the image files) and caps samples without a critical object at
``max_empty_share`` of each split (evenly spaced over the split; ``empty_capped``); both are counted in
``stats.json``. The row format is in :mod:`workbench.builders.instruct_rows`, the lengths in
:mod:`workbench.builders.instruct_length`, images in :mod:`workbench.builders.vlm_images`, the card and stats
in :mod:`workbench.builders.instruct_card`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from workbench.agent.scene import CriticalObjectPolicy, critical_contexts
from workbench.builders.boxes import BoxFormat
from workbench.builders.instruct_card import compute_stats, write_card, write_dataset_info
from workbench.builders.instruct_length import load_tokenizer, measure
from workbench.builders.instruct_processor import (
    CAMERA_ORDER,
    InstructProcessor,
    Payload,
    clip_camera,
    frame_views,
    pick_history,
)
from workbench.builders.instruct_rows import (
    IMAGE_TOKEN,
    OBJECTS_COLUMN,
    iter_rows,
    load_instruct_dataset,
    parquet_schema,
    to_hf_messages,
    validate_row,
)
from workbench.builders.manifest import (
    MANIFEST_FILE,
    fingerprint,
    item_ids_digest,
    settings_without,
    write_manifest,
)
from workbench.builders.scene_answer import Layout
from workbench.builders.shards import Tasks, WorkItem, run_shards
from workbench.builders.vlm_images import encode_resized, image_tokens, output_size
from workbench.config import check, save_config, to_dict
from workbench.errors import ConfigError, LogError
from workbench.fileio import output_lock, write_bytes_atomic
from workbench.logs.check import valid_episodes
from workbench.logs.schema import QA_KINDS, Frame

__all__ = ["CAMERA_ORDER", "IMAGE_TOKEN", "MODES", "OBJECTS_COLUMN", "RESIZE_MODES", "InstructConfig",
           "InstructProcessor", "build_instruct", "compute_stats", "encode_resized", "image_tokens", "iter_rows",
           "load_instruct_dataset", "load_tokenizer", "measure", "output_size", "parquet_schema", "pick_history",
           "plan_items", "to_hf_messages", "validate_row"]

Mode = Literal["multi_view", "multi_frame", "drivelm_qa"]
ResizeMode = Literal["aspect", "square", "longest"]
MODES = get_args(Mode)
RESIZE_MODES = get_args(ResizeMode)
DEFAULT_SYSTEM = ("You are the slow, deliberate system of an autonomous car. Describe the critical objects "
                  "of the scene and why they matter to the next driving decision.")


@dataclass
class InstructConfig:
    """Config of ``workbench build instruct`` (key=value overrides apply; ``policy.*`` for selection)."""

    mode: Mode = "multi_view"  # the default for every source (DriveLM too); drivelm_qa is asked for explicitly
    box_format: BoxFormat = "qwen2.5-vl"
    cameras: list[str] | None = None  # views per sample, in order (None: the spec's, else every camera)
    image_size: int = 448  # px of the longest side of the written images (0: copy the originals unchanged)
    resize_mode: ResizeMode = "aspect"  # aspect: ratio kept, sides on the family's patch multiple; square; longest
    image_ext: str = ".jpg"
    jpeg_quality: int = 90
    num_frames: int = 5  # multi_frame: frames per sample (the last current)
    frame_hz: float = 2.0  # multi_frame: spacing of those frames
    frame_stride: int = 1  # use every Nth frame of an episode as a sample's current frame
    dedup_clips: bool = True  # multi_frame: drop clips whose images equal an earlier clip's (counted)
    max_empty_share: float = 0.2  # at most this share of a split's samples has no critical object (counted)
    qa_kinds: list[str] = field(default_factory=lambda: list(QA_KINDS))  # drivelm_qa
    qa_turns_per_sample: int = 12  # drivelm_qa: Q/A pairs per dialogue (0: all of a frame in one)
    min_pixels: int = 56 * 56  # Qwen2.5-VL processor's pixel bounds: boxes and token counts use them
    max_pixels: int = 448 * 448
    internvl_max_tiles: int = 12  # InternVL processor's max_patches (image token counts)
    tokenizer: str | None = None  # a tokenizer folder (AutoTokenizer): exact text token counts, cutoff_len applies
    cutoff_len: int = 4096  # tokens, image tokens included; with a tokenizer longer samples are dropped, counted
    system_prompt: str | None = DEFAULT_SYSTEM
    elaborate: bool = True  # add the per-object elaboration (multi_view, multi_frame)
    include_empty: bool = True  # keep samples with no critical object (up to max_empty_share)
    policy: CriticalObjectPolicy = field(default_factory=CriticalObjectPolicy)
    dataset_name: str = "leapvad_instruct"  # entry names in dataset_info.json and the card title
    seed: int = 0
    workers: int = 1
    shard_size: int = 200  # samples (work items) per shard
    skip_bad: bool = False
    overwrite: bool = False

    def validate(self) -> None:
        if self.image_size < 0 or (0 < self.image_size < 28):
            raise ConfigError(f"image_size must be 0 (keep) or >= 28 px, got {self.image_size}")
        if self.image_ext.lower() not in (".jpg", ".jpeg", ".png"):
            raise ConfigError(f"image_ext {self.image_ext!r} must be .jpg or .png")
        if self.num_frames < 1 or self.frame_hz <= 0 or self.frame_stride < 1:
            raise ConfigError("num_frames >= 1, frame_hz > 0 and frame_stride >= 1 are required")
        bad = [k for k in self.qa_kinds if k not in QA_KINDS]
        if bad:
            raise ConfigError(f"qa_kinds {bad} not in {QA_KINDS}")
        if self.qa_turns_per_sample < 0:
            raise ConfigError("qa_turns_per_sample must be >= 0")
        if self.workers < 1 or self.shard_size < 1 or self.cutoff_len < 1 or self.internvl_max_tiles < 1:
            raise ConfigError("workers, shard_size, cutoff_len and internvl_max_tiles must be >= 1")
        if self.min_pixels > self.max_pixels:
            raise ConfigError("min_pixels must be <= max_pixels")
        if not 0.0 <= self.max_empty_share <= 1.0:
            raise ConfigError(f"max_empty_share must be in [0, 1], got {self.max_empty_share}")


# ------------------------------------------------------------------------------------------- planning

def episode_layout(ep: Any) -> Layout | None:
    """The scene layout an episode names (native simulator logs: ``extras.scenario``, ``params.lanes``)."""
    name = ep.extras.get("scenario") if isinstance(ep.extras, dict) else None
    if not name:
        return None
    lanes = (ep.extras.get("params") or {}).get("lanes")
    return Layout(str(name), int(lanes) if isinstance(lanes, int) else None)


class _ClipHasher:
    """sha256 of a clip's image files (each file read once per build)."""

    def __init__(self) -> None:
        self._files: dict[str, str] = {}

    def __call__(self, clip: list[Frame], camera: str) -> str:
        h = hashlib.sha256()
        for f in clip:
            path = f.cameras[camera].image_path
            if path not in self._files:
                try:
                    self._files[path] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
                except OSError:
                    self._files[path] = f"missing:{path}"  # the processor reports it
            h.update(self._files[path].encode())
        return h.hexdigest()


def _is_empty(frame: Frame, cfg: InstructConfig, cameras: list[str] | None) -> bool:
    try:
        views = [clip_camera(frame, cameras)] if cfg.mode == "multi_frame" else frame_views(frame, cameras)
    except LogError:
        return False  # the processor raises it with the record
    return not critical_contexts(frame, dataclasses.replace(cfg.policy, cameras=views))


def _cap_empty(items: list[tuple[WorkItem, bool]], share: float, counters: dict[str, int]) -> list[WorkItem]:
    """Keep every non-empty item and at most ``share`` of the split as empty ones, evenly spaced."""
    empty = [i for i, (_, e) in enumerate(items) if e]
    full = len(items) - len(empty)
    cap = len(empty) if share >= 1.0 else int(share * full / (1.0 - share))
    keep = set(empty) if cap >= len(empty) else {empty[(k * len(empty)) // cap] for k in range(cap)} if cap else set()
    counters["empty_capped"] = counters.get("empty_capped", 0) + len(empty) - len(keep)
    counters["empty_kept"] = counters.get("empty_kept", 0) + len(keep)
    return [it for i, (it, e) in enumerate(items) if not e or i in keep]


def plan_items(spec: Any, cfg: InstructConfig, counters: dict[str, int] | None = None) -> list[WorkItem]:
    """One work item per sample, in episode then frame order (frames hold paths, not pixels); duplicate clips
    and surplus empty samples are left out and counted in ``counters`` (module docstring)."""
    counters = counters if counters is not None else {}
    cameras = cfg.cameras if cfg.cameras else (spec.cameras or None)
    by_split: dict[str, list[tuple[WorkItem, bool]]] = {}
    hasher, seen = _ClipHasher(), set()
    for ep in valid_episodes(spec.reader()):
        split = spec.split_of(ep)
        frames, layout = ep.frames, episode_layout(ep)
        ts = [f.timestamp_us for f in frames]
        for i in range(0, len(frames), cfg.frame_stride):
            f = frames[i]
            if cfg.mode == "multi_frame":
                clip = pick_history(frames, i, cfg.num_frames, cfg.frame_hz, ts)
                if clip is None:
                    continue
                if cfg.dedup_clips and all(clip_camera(c, cameras) in c.cameras for c in clip):
                    digest = hasher(clip, clip_camera(f, cameras))
                    if digest in seen:
                        counters["duplicate_clips"] = counters.get("duplicate_clips", 0) + 1
                        continue
                    seen.add(digest)
                payload = Payload(cfg.mode, ep.source, clip, layout)
            elif cfg.mode == "drivelm_qa" and not f.qa:
                counters["frames_without_qa"] = counters.get("frames_without_qa", 0) + 1  # said, not silent
                continue
            else:
                payload = Payload(cfg.mode, ep.source, [f], layout)
            empty = cfg.mode != "drivelm_qa" and _is_empty(f, cfg, cameras)
            by_split.setdefault(split, []).append((WorkItem(f"{ep.episode_id}/{f.index:06d}", split, payload), empty))
    if cfg.mode == "drivelm_qa":  # QA dialogues are not about critical objects: no cap
        return [it for split_items in by_split.values() for it, _ in split_items]
    share = cfg.max_empty_share if cfg.include_empty else 0.0
    return [it for split_items in by_split.values() for it in _cap_empty(split_items, share, counters)]


def _fingerprint(spec: Any, cfg: InstructConfig, items: list[WorkItem]) -> str:
    spec_d = {k: v for k, v in to_dict(spec).items() if k != "spec_path"}
    return fingerprint([settings_without(cfg, "workers", "overwrite", "skip_bad"), spec_d, item_ids_digest(items)])


# ------------------------------------------------------------------------------------------- build

def build_instruct(spec: Any, out_dir: str | os.PathLike, cfg: InstructConfig, progress: bool = True, *,
                   tasks: Tasks | None = None) -> dict:
    """Build the instruction dataset of ``spec`` (a :class:`~workbench.logs.spec.DatasetSpec`) into
    ``out_dir``; resumable (same arguments -> finished shards are skipped, same bytes). Returns stats.

    ``tasks``: build only one task's shards of a job array; the last task to finish (or
    ``Tasks(finalize_only=True)``) merges them and writes the outputs; the others return their status
    (``complete: False``). The folder is locked for the build (another build into it fails at once)."""
    check(cfg)
    tasks = tasks or Tasks()
    with output_lock(out_dir, tasks.num_tasks, tasks.task_index, tasks.finalize_only):
        return _build(spec, Path(out_dir), cfg, progress, tasks)


def _build(spec: Any, out: Path, cfg: InstructConfig, progress: bool, tasks: Tasks) -> dict:
    tasks.check_overwrite(cfg.overwrite)
    if cfg.overwrite and (out / "shards").is_dir():
        # Only a folder this builder made is cleared (it has shards/), so stale shards never mix in.
        for name in ("shards", "data", "images", "preview"):
            shutil.rmtree(out / name, ignore_errors=True)
        for p in [*out.glob("*.jsonl"), out / MANIFEST_FILE]:
            p.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    cameras = cfg.cameras if cfg.cameras else (spec.cameras or None)
    plan_counters: dict[str, int] = {}
    items = plan_items(spec, cfg, plan_counters)
    if not items:
        raise LogError(f"no samples: the input has no frames usable for mode {cfg.mode}", file=str(spec.input))
    fp = _fingerprint(spec, cfg, items)
    index = run_shards(out, items, InstructProcessor(cfg, str(out), cameras), tasks=tasks, fingerprint=fp,
                       shard_size=cfg.shard_size, workers=cfg.workers, skip_bad=cfg.skip_bad,
                       schema=parquet_schema(), overwrite=cfg.overwrite, progress=progress, desc="build instruct")
    if not index["complete"]:
        return index  # this task's status; another process merges
    splits = {s: n for s, n in index["splits"].items() if n}
    index = {**index, "splits": splits}
    stats = compute_stats(out, index, cfg, plan_counters)
    write_bytes_atomic(out / "stats.json", json.dumps(stats, indent=1).encode())
    write_dataset_info(out, cfg, list(splits))
    write_card(out, cfg, spec, stats)
    save_config({"instruct": cfg, "spec": spec}, out / "config.yaml")
    write_manifest(out, builder="instruct", config=cfg, specs=[spec], counts=dict(splits),
                   splits={s: f"{s}.jsonl" for s in splits},
                   info={"parquet": {s: f"data/{s}-*.parquet" for s in splits},
                         "dataset_info": "dataset_info.json", "bad": len(index["bad"])})
    return stats
