"""The row format of the instruction data: building, checking, reading and converting one row.

``{"id", "mode", "messages": [{"role", "content"}…], "images": [relative paths], "image_sizes": [[w, h]…]
(of the written images), "source_image_sizes": [[w, h]…] (of the originals), "referred_objects": [{"track_id", "category", "camera", "image_index", "xyxy" (pixels
on the ORIGINAL image), "image_size" ([w, h] of the original), "distance_m", "lane", "motion", "speed_mps",
"reasons"}…], "source": {"source", "episode_id", "frame_index", "token"}, "num_tokens", "answer_tokens",
"image_tokens", "length_method"}``.

The model-agnostic boxes are in ``referred_objects``, a name neither LLaMA-Factory nor ms-swift reserves:
ms-swift 4.x treats a top-level ``objects`` column as its own grounding data (a dict) and deletes rows whose
``objects`` has another shape; LLaMA-Factory reads only the columns ``dataset_info.json`` names.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from workbench.agent.scene import ObjectContext
from workbench.builders.boxes import box_inside
from workbench.errors import LogError

IMAGE_TOKEN = "<image>"
OBJECTS_COLUMN = "referred_objects"


def object_row(ctx_or_obj: Any, camera: str, image_index: int, xyxy: tuple, size: tuple[int, int], **kw: Any) -> dict:
    """One ``referred_objects`` entry from a critical-object context or a bare ``Object`` (``motion``,
    ``reasons``, ``category`` may be given for the latter)."""
    base = {"camera": camera, "image_index": image_index, "xyxy": [float(v) for v in xyxy],
            "image_size": [int(size[0]), int(size[1])]}
    if isinstance(ctx_or_obj, ObjectContext):
        c = ctx_or_obj
        return {"track_id": c.obj.track_id, "category": c.obj.category, **base, "distance_m": c.distance_m,
                "lane": c.lane, "motion": c.motion, "speed_mps": float(c.speed_mps), "reasons": list(c.reasons)}
    o = ctx_or_obj
    if o is None:  # an element only the text names (DriveLM's traffic-element lists)
        return {"track_id": kw["track_id"], "category": kw["category"], **base, "distance_m": None, "lane": "other",
                "motion": "unknown", "speed_mps": 0.0, "reasons": kw.get("reasons", ["referred"])}
    return {"track_id": o.track_id, "category": kw.get("category", o.category), **base, "distance_m": o.distance,
            "lane": o.lane_relation or "other", "motion": kw.get("motion", "unknown"),
            "speed_mps": float(math.hypot(*o.velocity)), "reasons": kw.get("reasons", ["referred"])}


def validate_row(row: dict, record: str) -> None:
    """Build-time checks of one row; raises LogError naming the record: one ``<image>`` per image, roles
    alternating user/assistant after an optional system message and ending with assistant, every box inside
    its original image and every ``image_index`` valid."""
    msgs = row["messages"]
    n_img = sum(m["content"].count(IMAGE_TOKEN) for m in msgs)
    if n_img != len(row["images"]):
        raise LogError(f"{n_img} {IMAGE_TOKEN} placeholders but {len(row['images'])} images", record=record, field="messages")
    roles = [m["role"] for m in msgs]
    if roles and roles[0] == "system":
        roles = roles[1:]
    if not roles or roles[-1] != "assistant" or any(r != ("user", "assistant")[i % 2] for i, r in enumerate(roles)):
        raise LogError(f"roles must alternate user/assistant and end with assistant, got {roles}", record=record,
                       field="messages")
    for o in row[OBJECTS_COLUMN]:
        if not box_inside(o["xyxy"], tuple(o["image_size"])):
            raise LogError(f"box {o['xyxy']} is outside its {o['image_size'][0]}x{o['image_size'][1]} image",
                           record=record, field=f"{OBJECTS_COLUMN}.{o['track_id']}.xyxy")
        if not 0 <= o["image_index"] < len(row["images"]):
            raise LogError(f"image_index {o['image_index']} but {len(row['images'])} images", record=record,
                           field=f"{OBJECTS_COLUMN}.{o['track_id']}.image_index")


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
        ("source_image_sizes", pa.list_(pa.list_(pa.int32()))), (OBJECTS_COLUMN, pa.list_(obj)),
        ("source", pa.struct([("source", pa.string()), ("episode_id", pa.string()), ("frame_index", pa.int64()),
                              ("token", pa.string())])),
        ("num_tokens", pa.int64()), ("answer_tokens", pa.int64()), ("image_tokens", pa.int64()),
        ("length_method", pa.string()),
    ])


def iter_rows(out_dir: str | os.PathLike, split: str) -> Iterator[dict]:
    """Rows of ``OUT/{split}.jsonl`` as written."""
    with open(Path(out_dir) / f"{split}.jsonl") as fh:
        for line in fh:
            yield json.loads(line)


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
