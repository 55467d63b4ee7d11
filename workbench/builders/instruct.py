"""Instruction data for the VLM: critical-object dialogues (summary + elaboration) and DriveLM QA.

``build_instruct(spec, out_dir, cfg) -> stats`` reads a dataset spec's episodes and writes::

    OUT/
      train.jsonl, val.jsonl      messages + images rows (LLaMA-Factory / ms-swift convention)
      dataset_info.json           LLaMA-Factory entries ``{name}_train`` / ``{name}_val`` (sharegpt + tags)
      data/{split}-NNNNN.parquet  the same rows for ``datasets.load_dataset(OUT)`` (images as relative paths)
      images/EPISODE/CAMERA/FRAME.jpg   the (re-encoded, resized) images the rows refer to
      shards/                     per-shard JSONL + ``.done`` markers (resume state)
      stats.json, README.md, config.yaml, manifest.json

Modes (``InstructConfig.mode``)
-------------------------------
* ``multi_view``: one sample per frame; one image per camera of ``cameras`` (any subset of the frame's
  views, in that order); the answer is ``Summary: …`` + ``Elaboration: …`` (see
  :mod:`workbench.runtime.scene_text` and :mod:`workbench.builders.scene_answer`; ``elaborate=false`` drops the elaboration).
* ``multi_frame``: one sample per frame with a full history: ``num_frames`` frames at ``frame_hz`` from one
  camera (``cameras[0]``, else ``CAM_FRONT``, else the first), the last frame current; summary only, with
  per-object velocity, trend, distance and the box in the last frame.
* ``drivelm_qa``: multi-turn dialogues (``qa_turns_per_sample`` Q/A pairs each) from a frame's DriveLM QA
  (``qa_kinds``); c-tags
  ``<c1,CAM_FRONT,x,y>`` are rendered as ``<ref>In CAM_FRONT, a car</ref><box>…</box>`` with the matched
  object's box in that camera, else the point.

Rows
----
``{"id", "mode", "messages": [{"role", "content"}…], "images": [relative paths], "image_sizes": [[w, h]…]
(of the written images), "objects": [{"track_id", "category", "camera", "image_index", "xyxy" (pixels on
the ORIGINAL image), "image_size" ([w, h] of the original), "distance_m", "lane", "motion", "speed_mps",
"reasons"}…], "source": {"source", "episode_id", "frame_index", "token"}, "num_tokens"}``.
Boxes in the text are rendered per ``box_format`` (:mod:`workbench.builders.boxes`); ``objects`` keeps
them model-agnostic so another format can be rendered later from the same rows.

Training with ms-swift: ms-swift reserves a top-level ``objects`` key for its own grounding format (a dict
``{"ref": [...], "bbox": [[...]], "bbox_type", "image_id"}`` filling ``<ref-object>``/``<bbox>``
placeholders); its ``RowPreprocessor._check_objects`` calls ``objects.keys()``, so with our list-valued
column every row fails and is silently dropped. Rename it away: ``swift sft --dataset OUT/train.jsonl
--columns '{"objects": "wb_objects"}' …`` (run from ``OUT`` or set ``ROOT_IMAGE_DIR=OUT`` for the
relative image paths); the renamed column is dropped with the other non-standard ones. LLaMA-Factory reads
only the ``messages``/``images`` columns named in ``dataset_info.json``.

Checks at build time: one ``<image>`` per image; every box inside its image; with a ``tokenizer``, samples
longer than ``cutoff_len`` tokens (image tokens included) are dropped and counted, never truncated; a
warning when text-only and image samples are mixed.
"""

from __future__ import annotations

import bisect
import dataclasses
import hashlib
import json
import logging
import math
import os
import random
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.builders.boxes import BOX_FORMATS, box_inside, format_point, qwen_image_tokens
from workbench.builders.scene_answer import BoxStyle, render_answer, render_multiframe_summary
from workbench.builders.shards import ItemOutput, WorkItem, run_shards
from workbench.config import save_config, to_dict
from workbench.errors import ConfigError, LogError
from workbench.fileio import write_bytes_atomic
from workbench.logs.schema import QA_KINDS, Frame
from workbench.runtime.scene import CriticalObjectPolicy, ObjectContext, critical_contexts
from workbench.runtime.vocabulary import CTAG_RE, category_noun, parse_ctag

log = logging.getLogger(__name__)

MODES = ("multi_view", "multi_frame", "drivelm_qa")
RESIZE_MODES = ("square", "longest")
IMAGE_TOKEN = "<image>"
#: Order of views in a sample when ``cameras`` is not given (others follow in the frame's order).
CAMERA_ORDER = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_BACK")
DEFAULT_SYSTEM = ("You are the slow, deliberate system of an autonomous car. Describe the critical objects "
                  "of the scene and why they matter to the next driving decision.")
_QUESTIONS_MV = ["Describe the critical objects in these views and how they affect ego's next decision.",
                 "Which objects in the scene are critical for driving? Summarise, then explain each one.",
                 "Identify the critical objects and explain why each matters for ego."]
_QUESTIONS_MF = ["These are the last {n} frames at {hz:g} Hz; the last one is current. Summarise the critical "
                 "objects with their speed, trend, distance and box in the current frame.",
                 "From this {n}-frame clip ({hz:g} Hz, the last frame current), list the critical objects with "
                 "their velocity, motion trend, distance and current box."]


@dataclass
class InstructConfig:
    """Config of ``workbench build instruct`` (key=value overrides apply; ``policy.*`` for selection)."""

    mode: str = "multi_view"  # multi_view | multi_frame | drivelm_qa
    box_format: str = "qwen2.5-vl"  # qwen-vl | qwen2-vl | qwen2.5-vl | internvl
    cameras: list[str] | None = None  # views per sample, in order (None: the spec's, else every camera)
    image_size: int = 448  # px of the written images (0: copy the originals unchanged)
    resize_mode: str = "square"  # square: image_size × image_size; longest: longest side = image_size
    image_ext: str = ".jpg"
    jpeg_quality: int = 90
    num_frames: int = 5  # multi_frame: frames per sample (the last current)
    frame_hz: float = 2.0  # multi_frame: spacing of those frames
    frame_stride: int = 1  # use every Nth frame of an episode as a sample's current frame
    qa_kinds: list[str] = field(default_factory=lambda: list(QA_KINDS))  # drivelm_qa
    qa_turns_per_sample: int = 12  # drivelm_qa: Q/A pairs per dialogue (0: all of a frame in one)
    min_pixels: int = 56 * 56  # Qwen2.5-VL processor's pixel bounds: boxes and token counts use them
    max_pixels: int = 448 * 448
    tokenizer: str | None = None  # a tokenizer folder (AutoTokenizer); enables token counts and cutoff_len
    cutoff_len: int = 4096  # tokens, image tokens included; longer samples are dropped and counted
    system_prompt: str | None = DEFAULT_SYSTEM
    elaborate: bool = True  # multi_view: add the elaboration (training only)
    include_empty: bool = True  # keep samples with no critical object
    policy: CriticalObjectPolicy = field(default_factory=CriticalObjectPolicy)
    dataset_name: str = "leapvad_instruct"  # entry names in dataset_info.json and the card title
    seed: int = 0
    workers: int = 1
    shard_size: int = 200  # samples (work items) per shard
    skip_bad: bool = False
    overwrite: bool = False

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode {self.mode!r} is not one of {MODES}")
        if self.box_format not in BOX_FORMATS:
            raise ConfigError(f"box_format {self.box_format!r} is not one of {BOX_FORMATS}")
        if self.resize_mode not in RESIZE_MODES:
            raise ConfigError(f"resize_mode {self.resize_mode!r} is not one of {RESIZE_MODES}")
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
        if self.workers < 1 or self.shard_size < 1 or self.cutoff_len < 1:
            raise ConfigError("workers, shard_size and cutoff_len must be >= 1")
        if self.min_pixels > self.max_pixels:
            raise ConfigError("min_pixels must be <= max_pixels")


# ------------------------------------------------------------------------------------------- images

def output_size(width: int, height: int, cfg: InstructConfig) -> tuple[int, int]:
    """(width, height) an image of this size is written at."""
    if cfg.image_size == 0:
        return width, height
    if cfg.resize_mode == "square":
        return cfg.image_size, cfg.image_size
    s = cfg.image_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def encode_resized(src: str, dst: Path, size: tuple[int, int], cfg: InstructConfig,
                   expect: tuple[int, int] | None = None) -> None:
    """Decode ``src``, resize to ``size`` = (w, h) (cv2 INTER_AREA when shrinking) and encode to ``dst``
    atomically. Raises LogError naming the file when it cannot be decoded or has an unexpected size.

    A JPEG at least twice the target on both sides is decoded at half resolution by libjpeg's DCT scaling
    (``IMREAD_REDUCED_COLOR_2``): about twice as fast, and the following area resize hides the difference."""
    import cv2

    reduce = (expect is not None and src.lower().endswith((".jpg", ".jpeg"))
              and size[0] * 2 <= expect[0] and size[1] * 2 <= expect[1])
    img = cv2.imread(src, cv2.IMREAD_REDUCED_COLOR_2 if reduce else cv2.IMREAD_COLOR)
    if img is None:
        raise LogError("cannot read or decode image", file=src)
    h, w = img.shape[:2]
    if expect is not None:
        want = (-(-expect[0] // 2), -(-expect[1] // 2)) if reduce else tuple(expect)
        if (w, h) != want:
            real = (w * 2, h * 2) if reduce else (w, h)
            raise LogError(f"image is about {real[0]}x{real[1]} but the log says {expect[0]}x{expect[1]}", file=src,
                           field="width/height")
    if (w, h) != tuple(size):
        interp = cv2.INTER_AREA if size[0] * size[1] < w * h else cv2.INTER_LINEAR
        img = cv2.resize(img, size, interpolation=interp)
    ext = dst.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality] if ext in (".jpg", ".jpeg") else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise LogError("cannot encode image", file=str(dst))
    write_bytes_atomic(dst, buf.tobytes())


# ------------------------------------------------------------------------------------------- tokens

_TOKENIZERS: dict[str, Any] = {}


def _tokenizer(path: str) -> Any:
    if path not in _TOKENIZERS:
        from transformers import AutoTokenizer

        _TOKENIZERS[path] = AutoTokenizer.from_pretrained(path)
    return _TOKENIZERS[path]


def image_token_count(size: tuple[int, int], cfg: InstructConfig) -> int:
    """Tokens one image of ``size`` = (w, h) costs the target model, start/end markers included.

    Qwen-family formats: Qwen2/2.5-VL's rule for the configured min/max pixels (+2 for
    ``<|vision_start|>``/``<|vision_end|>``); ``internvl``: 256 per 448-px tile, one tile (+2);
    ``qwen-vl``: 256 (+2)."""
    if cfg.box_format in ("qwen2-vl", "qwen2.5-vl"):
        return qwen_image_tokens(size[1], size[0], cfg.min_pixels, cfg.max_pixels) + 2
    return 256 + 2


def count_tokens(messages: list[dict], image_sizes: list[tuple[int, int]], cfg: InstructConfig) -> tuple[int, int]:
    """(tokens of the chat-formatted sample, image tokens included; tokens of the assistant answers).

    When the tokenizer has Qwen's vision tokens, each ``<image>`` is replaced by
    ``<|vision_start|><|image_pad|><|vision_end|>`` and the pad counted ``image tokens`` times, which is
    exactly what the Qwen2/2.5-VL processor feeds the model; otherwise the placeholder is dropped and
    :func:`image_token_count` added per image."""
    tok = _tokenizer(cfg.tokenizer)  # type: ignore[arg-type]
    qwen = tok.convert_tokens_to_ids("<|image_pad|>") not in (None, tok.unk_token_id)
    repl = "<|vision_start|><|image_pad|><|vision_end|>" if qwen else ""
    plain = [{"role": m["role"], "content": m["content"].replace(IMAGE_TOKEN, repl)} for m in messages]
    if getattr(tok, "chat_template", None):
        text = tok.apply_chat_template(plain, tokenize=False)
    else:
        text = "\n".join(m["content"] for m in plain)
    n = len(tok(text, add_special_tokens=False)["input_ids"])
    answer = sum(len(tok(m["content"], add_special_tokens=False)["input_ids"]) for m in plain if m["role"] == "assistant")
    extra = sum(image_token_count(s, cfg) - (3 if qwen else 0) for s in image_sizes)
    return n + extra, answer


# ------------------------------------------------------------------------------------------- samples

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


@dataclass
class _Payload:
    mode: str
    source: str
    frames: list[Frame]  # multi_frame: oldest first; else one frame


def _obj_row(ctx_or_obj: Any, camera: str, image_index: int, xyxy: tuple, size: tuple[int, int], **kw: Any) -> dict:
    if isinstance(ctx_or_obj, ObjectContext):
        c = ctx_or_obj
        return {"track_id": c.obj.track_id, "category": c.obj.category, "camera": camera, "image_index": image_index,
                "xyxy": [float(v) for v in xyxy], "image_size": [int(size[0]), int(size[1])],
                "distance_m": c.distance_m, "lane": c.lane, "motion": c.motion, "speed_mps": float(c.speed_mps),
                "reasons": list(c.reasons)}
    o = ctx_or_obj
    return {"track_id": o.track_id, "category": o.category, "camera": camera, "image_index": image_index,
            "xyxy": [float(v) for v in xyxy], "image_size": [int(size[0]), int(size[1])],
            "distance_m": o.distance, "lane": o.lane_relation or "other", "motion": kw.get("motion", "unknown"),
            "speed_mps": float(math.hypot(*o.velocity)), "reasons": kw.get("reasons", ["referred"])}


class InstructProcessor:
    """Turns one work item (a frame, or a clip for multi_frame) into one row; picklable for worker processes."""

    def __init__(self, cfg: InstructConfig, out_dir: str, cameras: list[str] | None):
        self.cfg = cfg
        self.out_dir = out_dir
        self.cameras = cameras

    # -- images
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

    def _views(self, frame: Frame) -> list[str]:
        # Without a camera list: the frame's cameras, front ones first (nuScenes lists CAM_BACK first).
        wanted = self.cameras if self.cameras else sorted(
            frame.cameras, key=lambda c: CAMERA_ORDER.index(c) if c in CAMERA_ORDER else len(CAMERA_ORDER))
        views = [c for c in wanted if c in frame.cameras]
        if not views:
            raise LogError(f"frame has none of the cameras {wanted} (it has {sorted(frame.cameras)})",
                           record=f"{frame.episode_id}/{frame.index}", field="cameras")
        return views

    def __call__(self, p: _Payload) -> ItemOutput:
        cfg = self.cfg
        frame = p.frames[-1]
        record = f"{frame.episode_id}/{frame.index}"
        sample_id = f"{frame.episode_id}/{frame.index:06d}"
        rng = random.Random(f"{cfg.seed}:{p.mode}:{sample_id}")
        if p.mode == "multi_frame":
            views = self._views(frame)
            cam = ("CAM_FRONT" if "CAM_FRONT" in views and not self.cameras else views[0])
            if any(cam not in f.cameras for f in p.frames):
                raise LogError(f"camera {cam} missing in the clip", record=record, field="cameras")
            images, sizes = zip(*(self._image(f, cam) for f in p.frames))
            views = [cam]
        else:
            views = self._views(frame)
            images, sizes = zip(*(self._image(frame, c) for c in views))
        fed = {c: s for c, s in zip(views, sizes)} if p.mode != "multi_frame" else {views[0]: sizes[-1]}
        style = BoxStyle(cfg.box_format, fed, cfg.min_pixels, cfg.max_pixels)
        system = [{"role": "system", "content": cfg.system_prompt}] if cfg.system_prompt else []
        dialogues: list[tuple[str, list[dict], list[dict]]] = []  # (id, turns, objects)
        if p.mode == "drivelm_qa":
            dialogues = self._drivelm_dialogues(frame, views, style, sample_id)
            if not dialogues:
                return ItemOutput([], {"skipped_no_qa": 1})
        else:
            policy = dataclasses.replace(cfg.policy, cameras=views)
            ctxs = critical_contexts(frame, policy)
            if not ctxs and not cfg.include_empty:
                return ItemOutput([], {"skipped_empty": 1})
            if p.mode == "multi_view":
                prefix = "".join(f"{c}: {IMAGE_TOKEN}\n" for c in views)
                answer = render_answer(frame, ctxs, rng, style, elaborate=cfg.elaborate)
                question = rng.choice(_QUESTIONS_MV)
            else:
                n = len(p.frames)
                prefix = "".join(f"Frame {i}{' (current)' if i == n else ''}: {IMAGE_TOKEN}\n" for i in range(1, n + 1))
                answer = "Summary: " + render_multiframe_summary(p.frames, ctxs, rng, style)
                question = rng.choice(_QUESTIONS_MF).format(n=n, hz=cfg.frame_hz)
            objects = []
            for c in ctxs:
                if c.camera is None or c.xyxy is None:
                    continue
                idx = len(images) - 1 if p.mode == "multi_frame" else views.index(c.camera)
                objects.append(_obj_row(c, c.camera, idx, c.xyxy, c.image_size or sizes[idx]))
            turns = [{"role": "user", "content": prefix + question}, {"role": "assistant", "content": answer}]
            dialogues = [(sample_id, turns, objects)]
        rows: list[dict] = []
        counters: dict[str, int] = {}
        for row_id, turns, objects in dialogues:
            messages = system + turns
            row = {"id": row_id, "mode": p.mode, "messages": messages, "images": list(images),
                   "image_sizes": [[int(w), int(h)] for w, h in sizes], "objects": objects,
                   "source": {"source": p.source, "episode_id": frame.episode_id, "frame_index": frame.index,
                              "token": frame.token}, "num_tokens": None, "answer_tokens": None}
            validate_row(row, record)
            if cfg.tokenizer:
                total, answer_tokens = count_tokens(messages, [tuple(s) for s in sizes], cfg)
                row["num_tokens"], row["answer_tokens"] = total, answer_tokens
                if total > cfg.cutoff_len:
                    counters["dropped_over_cutoff"] = counters.get("dropped_over_cutoff", 0) + 1
                    continue
            counters["samples"] = counters.get("samples", 0) + 1
            rows.append(row)
        return ItemOutput(rows, counters)

    def _drivelm_dialogues(self, frame: Frame, views: list[str], style: BoxStyle,
                           sample_id: str) -> list[tuple[str, list[dict], list[dict]]]:
        """DriveLM QA of a frame as dialogues of at most ``qa_turns_per_sample`` Q/A pairs; c-tags rendered
        as refs with the matched object's box in the tag's camera (else the tag's point)."""
        by_id = {o.track_id: o for o in frame.objects}

        def render(text: str, objects: list[dict], referred: set) -> str:
            def sub(m: re.Match) -> str:
                tag = parse_ctag(m.group(0))
                if tag is None or tag.camera not in frame.cameras:
                    return m.group(0)
                cam = frame.cameras[tag.camera]
                size = (cam.width, cam.height)
                obj = by_id.get(tag.id)
                # Category noun only: the source's look ("white sedan") would give away answers to its own
                # "What is the visual description of <c1,...>?" questions.
                noun = category_noun(obj.category) if obj is not None else "object"
                props = f"{'an' if noun[0] in 'aeiou' else 'a'} {noun} ({tag.id})"
                box2d = obj.boxes_2d.get(tag.camera) if obj is not None else None
                if box2d is not None:
                    coords = style.render(tag.camera, box2d.xyxy, size)
                    if tag.camera in views and (tag.id, tag.camera) not in referred:
                        referred.add((tag.id, tag.camera))
                        objects.append(_obj_row(obj, tag.camera, views.index(tag.camera), box2d.xyxy, size))
                elif tag.point is not None:
                    coords = format_point(tag.point, size, style.box_format,
                                          fed_size=(style.fed_sizes or {}).get(tag.camera),
                                          min_pixels=style.min_pixels, max_pixels=style.max_pixels)
                else:
                    return f"<ref>In {tag.camera}, {props}</ref>"
                return f"<ref>In {tag.camera}, {props}</ref><box>{coords}</box>"
            return CTAG_RE.sub(sub, text)

        qas = [q for q in frame.qa if q.kind in self.cfg.qa_kinds]
        step = self.cfg.qa_turns_per_sample or max(1, len(qas))
        out = []
        for k in range(0, len(qas), step):
            objects: list[dict] = []
            referred: set = set()
            turns = []
            for i, q in enumerate(qas[k:k + step]):
                content = render(q.question, objects, referred)
                if i == 0:
                    content = "".join(f"{c}: {IMAGE_TOKEN}\n" for c in views) + content
                turns += [{"role": "user", "content": content},
                          {"role": "assistant", "content": render(q.answer, objects, referred)}]
            out.append((f"{sample_id}/qa{k // step:03d}", turns, objects))
        return out


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", name)


def validate_row(row: dict, record: str) -> None:
    """Build-time checks of one row; raises LogError naming the record."""
    msgs = row["messages"]
    n_img = sum(m["content"].count(IMAGE_TOKEN) for m in msgs)
    if n_img != len(row["images"]):
        raise LogError(f"{n_img} {IMAGE_TOKEN} placeholders but {len(row['images'])} images", record=record, field="messages")
    roles = [m["role"] for m in msgs if m["role"] != "system"]
    if msgs and msgs[0]["role"] == "system":
        pass
    if not roles or roles[-1] != "assistant" or any(r != ("user", "assistant")[i % 2] for i, r in enumerate(roles)):
        raise LogError(f"roles must alternate user/assistant and end with assistant, got {roles}", record=record,
                       field="messages")
    for o in row["objects"]:
        if not box_inside(o["xyxy"], tuple(o["image_size"])):
            raise LogError(f"box {o['xyxy']} is outside its {o['image_size'][0]}x{o['image_size'][1]} image",
                           record=record, field=f"objects.{o['track_id']}.xyxy")


# ------------------------------------------------------------------------------------------- build

def parquet_schema() -> Any:
    """Arrow schema of the Parquet shards (``images`` are paths relative to the output folder)."""
    import pyarrow as pa

    obj = pa.struct([("track_id", pa.string()), ("category", pa.string()), ("camera", pa.string()),
                     ("image_index", pa.int32()), ("xyxy", pa.list_(pa.float64())), ("image_size", pa.list_(pa.int32())),
                     ("distance_m", pa.float64()), ("lane", pa.string()), ("motion", pa.string()),
                     ("speed_mps", pa.float64()), ("reasons", pa.list_(pa.string()))])
    return pa.schema([
        ("id", pa.string()), ("mode", pa.string()),
        ("messages", pa.list_(pa.struct([("role", pa.string()), ("content", pa.string())]))),
        ("images", pa.list_(pa.string())), ("image_sizes", pa.list_(pa.list_(pa.int32()))),
        ("objects", pa.list_(obj)),
        ("source", pa.struct([("source", pa.string()), ("episode_id", pa.string()), ("frame_index", pa.int64()),
                              ("token", pa.string())])),
        ("num_tokens", pa.int64()), ("answer_tokens", pa.int64()),
    ])


def plan_items(spec: Any, cfg: InstructConfig) -> list[WorkItem]:
    """One work item per sample, in episode then frame order (frames hold paths, not pixels)."""
    items: list[WorkItem] = []
    for ep in spec.reader().iter_episodes():
        split = spec.split_of(ep)
        frames = ep.frames
        ts = [f.timestamp_us for f in frames]
        for i in range(0, len(frames), cfg.frame_stride):
            f = frames[i]
            if cfg.mode == "multi_frame":
                clip = pick_history(frames, i, cfg.num_frames, cfg.frame_hz, ts)
                if clip is None:
                    continue
                payload = _Payload(cfg.mode, ep.source, clip)
            else:
                if cfg.mode == "drivelm_qa" and not f.qa:
                    continue
                payload = _Payload(cfg.mode, ep.source, [f])
            items.append(WorkItem(f"{ep.episode_id}/{f.index:06d}", split, payload))
    return items


def _fingerprint(spec: Any, cfg: InstructConfig, items: list[WorkItem]) -> str:
    conf = to_dict(cfg)
    for k in ("workers", "overwrite", "skip_bad"):
        conf.pop(k)
    spec_d = {k: v for k, v in to_dict(spec).items() if k != "spec_path"}
    ids = hashlib.sha256("\n".join(f"{i.split}:{i.item_id}" for i in items).encode()).hexdigest()
    return hashlib.sha256(json.dumps([conf, spec_d, ids], sort_keys=True, default=str).encode()).hexdigest()[:16]


def build_instruct(spec: Any, out_dir: str | os.PathLike, cfg: InstructConfig, progress: bool = True) -> dict:
    """Build the instruction dataset of ``spec`` (a :class:`~workbench.logs.spec.DatasetSpec`) into
    ``out_dir``; resumable (same arguments -> finished shards are skipped, same bytes). Returns stats."""
    cfg.validate()
    out = Path(out_dir)
    if cfg.overwrite and (out / "shards").is_dir():
        # Only a folder this builder made is cleared (it has shards/), so stale shards never mix in.
        for name in ("shards", "data", "images", "preview"):
            shutil.rmtree(out / name, ignore_errors=True)
        for p in out.glob("*.jsonl"):
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    cameras = cfg.cameras if cfg.cameras else (spec.cameras or None)
    items = plan_items(spec, cfg)
    if not items:
        raise LogError(f"no samples: the input has no frames usable for mode {cfg.mode}", file=str(spec.input))
    fp = _fingerprint(spec, cfg, items)
    manifest = run_shards(out, items, InstructProcessor(cfg, str(out), cameras), fingerprint=fp,
                          shard_size=cfg.shard_size, workers=cfg.workers, skip_bad=cfg.skip_bad,
                          schema=parquet_schema(), overwrite=cfg.overwrite, progress=progress, desc="build instruct")
    stats = compute_stats(out, manifest, cfg)
    write_bytes_atomic(out / "stats.json", json.dumps(stats, indent=1).encode())
    write_dataset_info(out, cfg, list(manifest["splits"]))
    write_card(out, cfg, spec, stats)
    save_config({"instruct": cfg, "spec": spec}, out / "config.yaml")
    return stats


def _quantiles(values: list[int]) -> dict:
    if not values:
        return {}
    v = sorted(values)
    return {"mean": round(sum(v) / len(v), 2), "p50": v[len(v) // 2], "p95": v[min(len(v) - 1, int(len(v) * 0.95))],
            "max": v[-1]}


def iter_rows(out_dir: str | os.PathLike, split: str):
    with open(Path(out_dir) / f"{split}.jsonl") as fh:
        for line in fh:
            yield json.loads(line)


def compute_stats(out: Path, manifest: dict, cfg: InstructConfig) -> dict:
    stats: dict[str, Any] = {"samples": dict(manifest["splits"]), "objects_per_category": {},
                             "boxes_per_sample": {}, "images_per_sample": {}, "answer_tokens": {}, "num_tokens": {},
                             "counters": manifest["counters"], "bad": len(manifest["bad"]),
                             "bad_items": manifest["bad"][:50], "warnings": []}
    cats: dict[str, int] = {}
    boxes_hist: dict[int, int] = {}
    boxes, imgs, ans, tot = [], [], [], []
    text_only = with_images = 0
    for split in manifest["splits"]:
        for row in iter_rows(out, split):
            for o in row["objects"]:
                cats[o["category"]] = cats.get(o["category"], 0) + 1
            n_box = sum(m["content"].count("<box>") for m in row["messages"])
            boxes.append(n_box)
            boxes_hist[n_box] = boxes_hist.get(n_box, 0) + 1
            imgs.append(len(row["images"]))
            if row["images"]:
                with_images += 1
            else:
                text_only += 1
            if row["answer_tokens"] is not None:
                ans.append(row["answer_tokens"])
                tot.append(row["num_tokens"])
    stats["objects_per_category"] = dict(sorted(cats.items()))
    stats["boxes_per_sample"] = {**_quantiles(boxes), "histogram": {str(k): boxes_hist[k] for k in sorted(boxes_hist)}}
    stats["images_per_sample"] = _quantiles(imgs)
    stats["answer_tokens"] = _quantiles(ans)
    stats["num_tokens"] = _quantiles(tot)
    stats["dropped_over_cutoff"] = manifest["counters"].get("dropped_over_cutoff", 0)
    if text_only and with_images:
        msg = f"{text_only} text-only and {with_images} image samples are mixed (some trainers batch them badly)"
        log.warning(msg)
        stats["warnings"].append(msg)
    return stats


def write_dataset_info(out: Path, cfg: InstructConfig, splits: list[str]) -> None:
    tags = {"role_tag": "role", "content_tag": "content", "user_tag": "user", "assistant_tag": "assistant",
            "system_tag": "system"}
    info = {f"{cfg.dataset_name}_{s}": {"file_name": f"{s}.jsonl", "formatting": "sharegpt",
                                "columns": {"messages": "messages", "images": "images"}, "tags": tags}
            for s in splits}
    write_bytes_atomic(out / "dataset_info.json", json.dumps(info, indent=2).encode())


def write_card(out: Path, cfg: InstructConfig, spec: Any, stats: dict) -> None:
    splits = list(stats["samples"])
    data_files = "\n".join(f"  - split: {s}\n    path: data/{s}-*.parquet" for s in splits)
    fmt = {"qwen-vl": "`(x1,y1),(x2,y2)` on 0–1000", "qwen2-vl": "`(x1,y1),(x2,y2)` on 0–1000",
           "qwen2.5-vl": "`[x1, y1, x2, y2]` absolute pixels on the image as the Qwen2.5-VL processor resizes it "
                         f"(min_pixels {cfg.min_pixels}, max_pixels {cfg.max_pixels})",
           "internvl": "`[[x1, y1, x2, y2]]` on 0–1000"}[cfg.box_format]
    size = "original size" if cfg.image_size == 0 else (
        f"{cfg.image_size}×{cfg.image_size} px" if cfg.resize_mode == "square" else f"longest side {cfg.image_size} px")
    text = f"""---
configs:
- config_name: default
  data_files:
{data_files}
---
# {cfg.dataset_name}

LeapVAD instruction data built by `workbench build instruct` (mode `{cfg.mode}`) from `{spec.name}`
(source `{spec.source}`). Splits are by episode/scene.

* Samples: {json.dumps(stats['samples'])}; dropped over `cutoff_len` {cfg.cutoff_len}: {stats['dropped_over_cutoff']};
  bad records skipped: {stats['bad']}.
* Objects per category: {json.dumps(stats['objects_per_category'])}
* Images: {size}, `{cfg.image_ext}`, built for a Qwen2.5-VL pixel cap of {cfg.max_pixels} pixels
  (LLaMA-Factory `image_max_pixels: {cfg.max_pixels}`, ms-swift `--max_pixels {cfg.max_pixels}`).
* Boxes in the text: `<ref>In CAMERA, properties</ref><box>…</box>` with {fmt}.
  The `objects` column keeps every box model-agnostic: pixel `xyxy` on the **original** image plus its
  `image_size` [w, h], and `image_index` into `images`.

## Files
* `train.jsonl` / `val.jsonl`: `messages` (system?, user, assistant …) + `images` (paths relative to this
  folder, one `<image>` placeholder per image, in order). LLaMA-Factory: `dataset_info.json` is here
  (`dataset_dir` = this folder, `template: qwen2_vl`).
* **ms-swift**: `objects` is one of ms-swift's standard keys, reserved for its grounding format: a dict
  `{{"ref": [str], "bbox": [[x1, y1, x2, y2]], "bbox_type": "real"|"norm1000", "image_id": [int]}}` that
  fills `<ref-object>`/`<bbox>` placeholders in the messages. Its row preprocessor calls `objects.keys()`,
  so our list-valued `objects` makes **every row fail and be dropped** (a logged warning, not an error).
  Our boxes are already rendered in the text, so rename the column away and ms-swift drops it with the other
  non-standard columns: run from this folder (image paths are relative to it, or set `ROOT_IMAGE_DIR` to it)
  `swift sft --model Qwen/Qwen2.5-VL-3B-Instruct --dataset train.jsonl --val_dataset val.jsonl
  --columns '{{"objects": "wb_objects"}}' --max_pixels {cfg.max_pixels} ...`.
* `data/*.parquet`: the same rows for `datasets.load_dataset("<this folder>")`. `images` are **relative
  paths (strings)**, not an `Image` feature: use `workbench.builders.instruct.load_instruct_dataset(dir,
  split)`, which resolves them and casts to `List(Image())`.
* `stats.json`, `config.yaml` (the resolved build config), `manifest.json` (shards), `images/`.
"""
    write_bytes_atomic(out / "README.md", text.encode())


def load_instruct_dataset(out_dir: str | os.PathLike, split: str = "train", decode_images: bool = True) -> Any:
    """The split as a ``datasets.Dataset`` with ``images`` as absolute paths, cast to ``List(Image())`` when
    ``decode_images``."""
    import datasets

    out = Path(out_dir).resolve()
    ds = datasets.load_dataset("parquet", data_files={split: str(out / "data" / f"{split}-*.parquet")}, split=split)
    ds = ds.map(lambda r: {"images": [str(out / p) for p in r["images"]]})
    if decode_images:
        ds = ds.cast_column("images", datasets.List(datasets.Image()))
    return ds


def to_hf_messages(row: dict, root: str | os.PathLike) -> list[dict]:
    """A row's messages in the ``transformers`` chat-template form: each ``<image>`` placeholder becomes an
    ``{"type": "image", "path": ABS_PATH}`` part, in order, the text around it ``{"type": "text"}`` parts."""
    root = Path(root)
    paths = iter(row["images"])
    out = []
    for m in row["messages"]:
        parts: list[dict] = []
        for k, chunk in enumerate(m["content"].split(IMAGE_TOKEN)):
            if k > 0:
                parts.append({"type": "image", "path": str(root / next(paths))})
            if chunk:
                parts.append({"type": "text", "text": chunk})
        out.append({"role": m["role"], "content": parts})
    return out
