"""One work item of ``build instruct`` (a frame, or a clip for multi_frame) -> its rows.

The processor writes the item's images (resized per :mod:`workbench.builders.vlm_images`), picks the critical
objects (``workbench.agent.scene``), renders the user turn and the answer (multi-view / multi-frame:
:mod:`workbench.builders.scene_answer`; DriveLM QA: :mod:`workbench.builders.drivelm_qa`), validates the row,
measures its length (:mod:`workbench.builders.instruct_length`) and, when counted with a tokenizer, drops
samples over ``cutoff_len``. It is picklable, so worker processes each get a copy (and load their own
tokenizer).
"""

from __future__ import annotations

import bisect
import dataclasses
import os
import random
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from workbench.agent.scene import critical_contexts
from workbench.builders.drivelm_qa import drivelm_dialogues
from workbench.builders.instruct_length import load_tokenizer, measure
from workbench.builders.instruct_rows import IMAGE_TOKEN, OBJECTS_COLUMN, object_row, validate_row
from workbench.builders.scene_answer import BoxStyle, Layout, render_answer, render_multiframe_answer
from workbench.builders.shards import ItemOutput
from workbench.builders.vlm_images import encode_resized, output_size
from workbench.errors import LogError
from workbench.fileio import write_bytes_atomic
from workbench.logs.schema import Frame

#: Order of views in a sample when ``cameras`` is not given (others follow in the frame's order).
CAMERA_ORDER = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_BACK")
QUESTIONS_MV = ["Describe the critical objects in these views and how they affect ego's next decision.",
                "Which objects in the scene are critical for driving? Summarise, then explain each one.",
                "Identify the critical objects and explain why each matters for ego.",
                "Summarise the scene for driving, then elaborate on every critical object."]
QUESTIONS_MF = ["These are the last {n} frames at {hz:g} Hz; the last one is current. Summarise the critical "
                "objects, then give each one's velocity, trend, distance and box in the current frame.",
                "From this {n}-frame clip ({hz:g} Hz, the last frame current), list the critical objects and "
                "describe how each moves: velocity, trend, distance now and its change, current box.",
                "Watch these {n} frames ({hz:g} Hz; the last is now). Which objects matter, and how are they "
                "moving relative to ego?"]


@dataclass
class Payload:
    mode: str
    source: str
    frames: list[Frame]  # multi_frame: oldest first; else one frame
    layout: Layout | None = None


def pick_history(frames: list[Frame], idx: int, n: int, hz: float,
                 timestamps: list[int] | None = None) -> list[Frame] | None:
    """``n`` frames ending at ``frames[idx]`` spaced 1/hz s apart (oldest first; for each, the frame nearest
    the target time within a quarter period); None when the history is too short or has a gap.
    ``timestamps``: the episode's ``timestamp_us`` list, to avoid recomputing it per frame."""
    ts = timestamps if timestamps is not None else [f.timestamp_us for f in frames]
    period = 1e6 / hz
    out = [frames[idx]]
    for k in range(1, n):
        target = ts[idx] - k * period
        j = bisect.bisect_left(ts, target, 0, idx)
        cands = [c for c in (j - 1, j) if 0 <= c < idx]
        best = min(cands, key=lambda c: abs(ts[c] - target), default=None)
        if best is None or abs(ts[best] - target) > period / 4:
            return None
        out.append(frames[best])
    return out[::-1]


def frame_views(frame: Frame, cameras: list[str] | None) -> list[str]:
    """The views of a sample: ``cameras`` the frame has, in that order; without a list, the frame's cameras
    front ones first (nuScenes lists CAM_BACK first). Raises LogError when none is there."""
    wanted = cameras if cameras else sorted(
        frame.cameras, key=lambda c: CAMERA_ORDER.index(c) if c in CAMERA_ORDER else len(CAMERA_ORDER))
    views = [c for c in wanted if c in frame.cameras]
    if not views:
        raise LogError(f"frame has none of the cameras {wanted} (it has {sorted(frame.cameras)})",
                       record=f"{frame.episode_id}/{frame.index}", field="cameras")
    return views


def clip_camera(frame: Frame, cameras: list[str] | None) -> str:
    """The one camera of a multi-frame clip: ``cameras[0]``, else CAM_FRONT, else the first view."""
    views = frame_views(frame, cameras)
    return "CAM_FRONT" if "CAM_FRONT" in views and not cameras else views[0]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", name)


class InstructProcessor:
    """Turns one work item into rows (module docstring)."""

    def __init__(self, cfg: Any, out_dir: str, cameras: list[str] | None):
        self.cfg = cfg
        self.out_dir = out_dir
        self.cameras = cameras
        self._tokenizer: Any = None  # loaded on first use; owned by this processor, never shared between builds

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_tokenizer": None}  # a worker loads its own copy

    @property
    def tokenizer(self) -> Any:
        if self._tokenizer is None:
            self._tokenizer = load_tokenizer(self.cfg.tokenizer)
        return self._tokenizer

    def _image(self, frame: Frame, camera: str) -> tuple[str, tuple[int, int]]:
        cam = frame.cameras[camera]
        size = output_size(cam.width, cam.height, self.cfg)
        ext = self.cfg.image_ext if self.cfg.image_size else Path(cam.image_path).suffix
        rel = Path("images") / _safe(frame.episode_id) / camera / f"{frame.index:06d}{ext}"
        dst = Path(self.out_dir) / rel
        if not dst.exists():  # written atomically, so an existing file is complete (shared by clips)
            dst.parent.mkdir(parents=True, exist_ok=True)
            if not os.path.exists(cam.image_path):
                raise LogError("image file is missing", file=cam.image_path,
                               record=f"{frame.episode_id}/{frame.index}", field=f"cameras.{camera}.image_path")
            if self.cfg.image_size == 0:
                write_bytes_atomic(dst, Path(cam.image_path).read_bytes())
            else:
                encode_resized(cam.image_path, dst, size, self.cfg, expect=(cam.width, cam.height))
        return rel.as_posix(), size

    def _scene(self, p: Payload, views: list[str], images: list[str], sizes: list, style: BoxStyle,
               rng: random.Random, sample_id: str) -> list[tuple[str, list[dict], list[dict]]]:
        """The one multi-view / multi-frame dialogue of an item."""
        cfg, frame = self.cfg, p.frames[-1]
        ctxs = critical_contexts(frame, dataclasses.replace(cfg.policy, cameras=views))
        if p.mode == "multi_view":
            prefix = "".join(f"{c}: {IMAGE_TOKEN}\n" for c in views)
            answer = render_answer(frame, ctxs, rng, style, elaborate=cfg.elaborate, cameras=views, layout=p.layout)
            question = rng.choice(QUESTIONS_MV)
        else:
            n = len(p.frames)
            prefix = "".join(f"Frame {i}{' (current)' if i == n else ''}: {IMAGE_TOKEN}\n" for i in range(1, n + 1))
            answer = render_multiframe_answer(p.frames, ctxs, rng, style, elaborate=cfg.elaborate, layout=p.layout)
            question = rng.choice(QUESTIONS_MF).format(n=n, hz=cfg.frame_hz)
        objects = []
        for c in ctxs:
            if c.camera is None or c.xyxy is None:
                continue
            idx = len(images) - 1 if p.mode == "multi_frame" else views.index(c.camera)
            objects.append(object_row(c, c.camera, idx, c.xyxy, c.image_size or sizes[idx]))
        turns = [{"role": "user", "content": prefix + question}, {"role": "assistant", "content": answer}]
        return [(sample_id, turns, objects)]

    def __call__(self, p: Payload) -> ItemOutput:
        cfg = self.cfg
        frame = p.frames[-1]
        record = f"{frame.episode_id}/{frame.index}"
        sample_id = f"{frame.episode_id}/{frame.index:06d}"
        rng = random.Random(f"{cfg.seed}:{p.mode}:{sample_id}")
        if p.mode == "multi_frame":
            cam = clip_camera(frame, self.cameras)
            if any(cam not in f.cameras for f in p.frames):
                raise LogError(f"camera {cam} missing in the clip", record=record, field="cameras")
            images, sizes = (list(x) for x in zip(*(self._image(f, cam) for f in p.frames)))
            views, fed = [cam], {cam: sizes[-1]}
            source_sizes = [(f.cameras[cam].width, f.cameras[cam].height) for f in p.frames]
        else:
            views = frame_views(frame, self.cameras)
            images, sizes = (list(x) for x in zip(*(self._image(frame, c) for c in views)))
            fed = dict(zip(views, sizes))
            source_sizes = [(frame.cameras[c].width, frame.cameras[c].height) for c in views]
        style = BoxStyle(cfg.box_format, fed, cfg.min_pixels, cfg.max_pixels)
        counters: dict[str, int] = {}
        if p.mode == "drivelm_qa":
            dialogues, counters = drivelm_dialogues(frame, views, style, sample_id, cfg.qa_kinds,
                                                    cfg.qa_turns_per_sample)
            if not dialogues:
                counters["skipped_no_qa"] = counters.get("skipped_no_qa", 0) + 1
        else:
            dialogues = self._scene(p, views, images, sizes, style, rng, sample_id)
        return ItemOutput(self._rows(p, dialogues, images, sizes, source_sizes, record, counters), counters)

    def _rows(self, p: Payload, dialogues: list, images: list[str], sizes: list, source_sizes: list, record: str,
              counters: dict[str, int]) -> list[dict]:
        cfg, frame = self.cfg, p.frames[-1]
        system = [{"role": "system", "content": cfg.system_prompt}] if cfg.system_prompt else []
        rows: list[dict] = []
        for row_id, turns, objects in dialogues:
            messages = system + turns
            row = {"id": row_id, "mode": p.mode, "messages": messages, "images": list(images),
                   "image_sizes": [[int(w), int(h)] for w, h in sizes],
                   "source_image_sizes": [[int(w), int(h)] for w, h in source_sizes], OBJECTS_COLUMN: objects,
                   "source": {"source": p.source, "episode_id": frame.episode_id, "frame_index": frame.index,
                              "token": frame.token}}
            validate_row(row, record)
            length = measure(messages, [tuple(s) for s in sizes], cfg, self.tokenizer if cfg.tokenizer else None)
            row.update(num_tokens=length["num_tokens"], answer_tokens=length["answer_tokens"],
                       image_tokens=length["image_tokens"], length_method=length["method"])
            if length["method"] == "tokenizer" and length["num_tokens"] > cfg.cutoff_len:
                counters["dropped_over_cutoff"] = counters.get("dropped_over_cutoff", 0) + 1
                continue
            counters["samples"] = counters.get("samples", 0) + 1
            rows.append(row)
        return rows
