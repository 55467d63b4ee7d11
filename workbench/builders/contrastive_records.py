"""The per-episode part of the contrastive-set builder (:mod:`workbench.builders.contrastive`): the camera
choice of a frame and :class:`ContrastiveProcessor`, which turns one episode into records (and, with
images=copy, writes its re-encoded images under ``images/``).

A record's ``decision`` is the analytic teacher's meta-action for the frame, made by the code path of
``workbench build memory`` (:func:`workbench.agent.experiences.frame_request`, then the teacher of
:class:`~workbench.agent.memory_config.MemoryConfig`'s defaults), so it equals the memory bank's S for the same
frame id; ``None`` where the teacher fails.
"""

from __future__ import annotations

import os
import re
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from workbench.agent.experiences import experience_id, frame_request, has_expert
from workbench.agent.labels import label_episode
from workbench.agent.memory_config import MemoryConfig
from workbench.agent.positives import steer_bin
from workbench.agent.teachers import Teacher, TeachRequest, get_teacher
from workbench.builders.instruct import encode_resized, output_size
from workbench.builders.shards import ItemOutput
from workbench.errors import LogError
from workbench.fileio import write_bytes_atomic
from workbench.logs.schema import Episode, Frame, ego_state_vector

if TYPE_CHECKING:
    from workbench.builders.contrastive import ContrastiveConfig

IMAGES_DIR = "images"
#: Camera names tried, in order, when no camera is configured ("the front camera").
FRONT_CAMERAS = ("CAM_FRONT", "front", "rgb_front", "FRONT", "camera_front", "rgb")


def pick_cameras(frame: Frame, cameras: list[str] | None) -> list[str] | None:
    """The camera names to use for ``frame`` (``None`` when one is missing)."""
    if cameras:
        return cameras if all(c in frame.cameras for c in cameras) else None
    for name in FRONT_CAMERAS:
        if name in frame.cameras:
            return [name]
    fronts = sorted(n for n in frame.cameras if "front" in n.lower() and not any(s in n.lower() for s in ("left", "right")))
    if fronts:
        return [fronts[0]]
    # A lone camera (e.g. the simulator's "top") is used unless its name says it looks elsewhere.
    if len(frame.cameras) == 1:
        only = next(iter(frame.cameras))
        if not any(s in only.lower() for s in ("back", "rear", "left", "right", "side")):
            return [only]
    return None


# ----------------------------------------------------------------------------------------- per episode

def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", name)


class DecisionLabeller:
    """The memory bank's S of frames: ``frame_request`` + the teacher of a :class:`MemoryConfig` (its defaults
    unless given), exactly as the bank builder's ``EpisodeProcessor`` calls them. The teacher is built on first
    use and never pickled (a worker builds its own)."""

    def __init__(self, memory: MemoryConfig | None = None):
        self.memory = memory or MemoryConfig()
        self._teacher: Teacher | None = None

    def __getstate__(self) -> dict:
        return {"memory": self.memory, "_teacher": None}

    @property
    def teacher(self) -> Teacher:
        if self._teacher is None:
            self._teacher = get_teacher(self.memory.teacher, getattr(self.memory, self.memory.teacher))
        return self._teacher

    def __call__(self, dataset: str, ep: Episode, frames: list[Frame]) -> list[str | None]:
        """S of each of ``frames`` (frames of ``ep``); ``None`` where the teacher failed."""
        mc = self.memory
        # The expert label only binds with teacher_mode=explain_expert; label it as the bank does then.
        experts = (dict(zip((f.index for f in ep.frames), label_episode(ep.frames, mc.labels), strict=True))
                   if mc.teacher_mode == "explain_expert" else {})
        reqs: list[TeachRequest] = []
        for f in frames:
            expert = experts.get(f.index) if has_expert(ep, f, mc.expert_labels) else None
            reqs.append(frame_request(f, experience_id(dataset, ep.episode_id, f.index), mc, expert)[0])
        out: list[str | None] = []
        for start in range(0, len(reqs), mc.batch_size):
            batch = reqs[start:start + mc.batch_size]
            results = self.teacher.teach(batch)
            if len(results) != len(batch):
                raise LogError(f"teacher {mc.teacher!r} returned {len(results)} results for {len(batch)} requests",
                               record=f"{dataset}/{ep.episode_id}")
            out.extend(None if r.failed else r.decision for r in results)
        return out


class ContrastiveProcessor:
    """Records of one episode (and, with images=copy, its re-encoded images); picklable for workers."""

    def __init__(self, cfg: ContrastiveConfig, out_dir: str):
        self.cfg = cfg
        self.out_dir = out_dir
        self.decisions = DecisionLabeller() if cfg.decisions else None

    def _image(self, dataset: str, frame: Frame, camera: str) -> str:
        cam = frame.cameras[camera]
        if self.cfg.images == "reference":
            return str(Path(cam.image_path).resolve())  # made relative to the dataset's root at the merge
        cfg = self.cfg
        ext = cfg.image_ext if cfg.image_size else Path(cam.image_path).suffix
        rel = Path(IMAGES_DIR) / _safe(dataset) / _safe(frame.episode_id) / _safe(camera) / f"{frame.index:06d}{ext}"
        dst = Path(self.out_dir) / rel
        if not dst.exists():  # written atomically: an existing file is complete (a resumed shard)
            if not os.path.exists(cam.image_path):
                raise LogError("image file is missing", file=cam.image_path,
                               record=f"{frame.episode_id}/{frame.index}", field=f"cameras.{camera}.image_path")
            if cfg.image_size == 0:
                write_bytes_atomic(dst, Path(cam.image_path).read_bytes())
            else:
                dst.parent.mkdir(parents=True, exist_ok=True)
                encode_resized(cam.image_path, dst, output_size(cam.width, cam.height, cfg), cfg,
                               expect=(cam.width, cam.height))
        return rel.as_posix()

    def __call__(self, payload: tuple[str, str, Episode]) -> ItemOutput:
        dataset, split, ep = payload
        cfg = self.cfg
        actions = label_episode(ep.frames, cfg.labels)
        rows: list[dict] = []
        kept: list[Frame] = []
        counters: Counter = Counter()
        for k, f in enumerate(ep.frames):
            if k % cfg.stride:
                continue
            if f.controls is None:
                counters["skipped_no_controls"] += 1
                continue
            cams = pick_cameras(f, cfg.cameras)
            if cams is None and cfg.require_images:
                counters["skipped_no_camera"] += 1
                continue
            cams = cams or []
            steer = float(np.clip(f.controls.steer, -1.0, 1.0))
            rows.append({
                "id": f"{dataset}/{ep.episode_id}/{f.index}",
                "images": [self._image(dataset, f, c) for c in cams], "cameras": cams,
                "ego_state": [float(v) for v in ego_state_vector(f)],
                "steer": steer, "brake_on": bool(f.controls.brake_on),
                "brake": float(f.controls.brake), "throttle": float(f.controls.throttle),
                "speed_mps": float(f.ego.speed), "meta_action": actions[k],
                "episode_id": ep.episode_id, "frame_index": f.index, "timestamp_us": f.timestamp_us,
                "dataset": dataset, "source": ep.source, "split": split,
                "steer_bin": int(steer_bin(np.array([steer]), cfg.steer_bins)[0]),
            })
            kept.append(f)
        decisions = self.decisions(dataset, ep, kept) if self.decisions is not None else [None] * len(rows)
        for r, d in zip(rows, decisions, strict=True):
            r["decision"] = d
        counters["records"] += len(rows)
        return ItemOutput(rows=rows, counters=dict(counters))
