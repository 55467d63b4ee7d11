"""What ``build instruct`` writes besides the rows: ``stats.json``, ``dataset_info.json`` and the dataset card.

Every number in the card comes from ``stats.json`` of the same build, and every check the card names ran
(the length method says whether token counts are exact or estimated); the trainer commands name only the
splits that exist, the template of the box format's family and a ``cutoff_len`` / ``max_length`` above the
longest sample (:func:`workbench.builders.instruct_length.recommended_cutoff`).
"""

from __future__ import annotations

import json
import logging
import re
from collections import Counter
from pathlib import Path
from typing import Any

from workbench.builders.instruct_length import recommended_cutoff
from workbench.builders.instruct_rows import OBJECTS_COLUMN, iter_rows
from workbench.builders.vlm_images import aspect_error
from workbench.fileio import write_bytes_atomic
from workbench.models.vlm import get_family

log = logging.getLogger(__name__)
_REF_BOX = re.compile(r"<ref>.*?</ref>(?:<box>.*?</box>)?", re.S)
_NUM = re.compile(r"\d+(?:\.\d+)?")


def skeleton(text: str) -> str:
    """An answer with its refs, boxes and numbers blanked: what is left is the template it came from."""
    return _NUM.sub("#", _REF_BOX.sub("<R>", text))


def _quantiles(values: list[int]) -> dict:
    if not values:
        return {}
    v = sorted(values)
    return {"mean": round(sum(v) / len(v), 2), "p50": v[len(v) // 2], "p95": v[min(len(v) - 1, int(len(v) * 0.95))],
            "max": v[-1]}


def _answer_stats(answers: list[str], questions: list[str]) -> dict:
    counts = Counter(answers)
    top, n_top = counts.most_common(1)[0] if counts else ("", 0)
    total = len(answers)
    return {"total": total, "distinct": len(counts), "distinct_share": round(len(counts) / total, 4) if total else 0.0,
            "most_frequent": top[:300], "most_frequent_count": n_top,
            "most_frequent_share": round(n_top / total, 4) if total else 0.0,
            "distinct_templates": len({skeleton(a) for a in answers}),
            "distinct_question_templates": len({skeleton(q) for q in questions})}


def compute_stats(out: Path, index: dict, cfg: Any, plan_counters: dict[str, int] | None = None) -> dict:
    """``stats.json`` of a merged build (docs/formats.md lists the keys)."""
    counters = {**(plan_counters or {}), **index["counters"]}
    cats: Counter[str] = Counter()
    boxes_hist: Counter[int] = Counter()
    boxes, imgs, ans, tot, img_tok, methods, aspect = [], [], [], [], [], Counter(), [0.0]
    answers, questions = [], []
    text_only = with_images = 0
    for split in index["splits"]:
        for row in iter_rows(out, split):
            cats.update(o["category"] for o in row[OBJECTS_COLUMN])
            n_box = sum(m["content"].count("<box>") for m in row["messages"])
            boxes.append(n_box)
            boxes_hist[n_box] += 1
            imgs.append(len(row["images"]))
            with_images += bool(row["images"])
            text_only += not row["images"]
            ans.append(row["answer_tokens"])
            tot.append(row["num_tokens"])
            img_tok.append(row["image_tokens"])
            methods[row["length_method"]] += 1
            answers += [m["content"] for m in row["messages"] if m["role"] == "assistant"]
            questions += [m["content"] for m in row["messages"] if m["role"] == "user"]
            aspect += [aspect_error(tuple(w), tuple(s)) for w, s in zip(row["image_sizes"], row["source_image_sizes"])]
    stats: dict[str, Any] = {
        "samples": dict(index["splits"]), "objects_per_category": dict(sorted(cats.items())),
        "boxes_per_sample": {**_quantiles(boxes), "histogram": {str(k): boxes_hist[k] for k in sorted(boxes_hist)}},
        "images_per_sample": _quantiles(imgs), "answer_tokens": _quantiles(ans), "num_tokens": _quantiles(tot),
        "image_tokens": _quantiles(img_tok),
        "length_method": "+".join(sorted(methods)) if methods else "none",
        "recommended_cutoff_len": recommended_cutoff(max(tot)) if tot else 0,
        "aspect_error_max": round(max(aspect), 5), "answers": _answer_stats(answers, questions),
        "counters": dict(sorted(counters.items())), "bad": len(index["bad"]), "bad_items": index["bad"][:50],
        "dropped_over_cutoff": counters.get("dropped_over_cutoff", 0), "warnings": []}
    if text_only and with_images:
        stats["warnings"].append(f"{text_only} text-only and {with_images} image samples are mixed (some trainers "
                                 "batch them badly)")
    share = stats["answers"]["most_frequent_share"]
    if share > 0.05 and stats["answers"]["total"] >= 20 and cfg.mode != "drivelm_qa":  # QA: DriveLM's own "Yes."
        stats["warnings"].append(f"the most frequent answer is {share:.1%} of all answers: "
                                 f"{stats['answers']['most_frequent'][:80]!r}")
    for w in stats["warnings"]:
        log.warning(w)
    return stats


def dataset_names(cfg: Any, splits: list[str]) -> dict[str, str]:
    return {s: f"{cfg.dataset_name}_{s}" for s in splits}


def write_dataset_info(out: Path, cfg: Any, splits: list[str]) -> None:
    tags = {"role_tag": "role", "content_tag": "content", "user_tag": "user", "assistant_tag": "assistant",
            "system_tag": "system"}
    info = {name: {"file_name": f"{s}.jsonl", "formatting": "sharegpt",
                   "columns": {"messages": "messages", "images": "images"}, "tags": tags}
            for s, name in dataset_names(cfg, splits).items()}
    write_bytes_atomic(out / "dataset_info.json", json.dumps(info, indent=2).encode())


LEARNS = {
    "multi_view": ("to name the critical objects around ego across the camera views, ground each one with a box "
                   "in the right view, and explain it (category and look, lane, distance, motion, why it matters "
                   "to the next decision); to state ego's speed and manoeuvre where the log has them",
                   "anything about how objects move over time beyond their logged velocity in one frame, "
                   "objects the critical-object policy does not select (they go unmentioned, which a model may "
                   "read as absent), or what the driver actually did next; the reasoning is template text over "
                   "ground truth, so it teaches a consistent vocabulary, not open-ended judgement"),
    "multi_frame": ("to read a short clip (the last frame current) and report each critical object's velocity, "
                    "trend (approaching, receding, crossing, stopping, stopped, crashed), distance now and its "
                    "change, with a box in the current frame; and ego's own speed change",
                    "anything outside the one camera of the clip, long-horizon prediction, or the exact numbers "
                    "of a new scene's physics: distances and speeds come from the logs' ground truth (a top-down "
                    "simulator image for native logs), so their scale is the source's"),
    "drivelm_qa": ("DriveLM's perception / prediction / planning questions and answers with every object "
                   "grounded as a ref + box in the build's format, over the camera images the text refers to",
                   "questions the given views cannot answer (they are dropped), DriveLM's own tag ids (never in "
                   "the text), and anything beyond DriveLM's annotations: the answers are DriveLM's text "
                   "verbatim apart from the refs"),
}


def _commands(cfg: Any, splits: list[str], cutoff: int) -> str:
    fam = get_family(cfg.box_format)
    lf_template, swift_template = fam.lf_template, fam.swift_template
    names = dataset_names(cfg, splits)
    train = [n for s, n in names.items() if s != "val"]
    lf = ["dataset_dir: PATH/TO/THIS/FOLDER", f"dataset: {','.join(train)}"]
    if "val" in names:
        lf.append(f"eval_dataset: {names['val']}")
    lf += [f"template: {lf_template}", f"cutoff_len: {cutoff}", f"image_max_pixels: {cfg.max_pixels}"]
    lf += list(fam.lf_options)
    swift = ["swift sft", f"--model {fam.hub_model}", f"--template {swift_template}"]
    swift += [f"--dataset {s}.jsonl" for s in splits if s != "val"]
    if "val" in names:
        swift.append("--val_dataset val.jsonl")
    swift += [f"--max_length {cutoff}", f"--max_pixels {cfg.max_pixels}"]
    lf_text = ("LLaMA-Factory has no Qwen-VL (v1) template: use ms-swift for this format.\n" if lf_template is None
               else "```yaml\n" + "\n".join(lf) + "\n```\n")
    return (f"**LLaMA-Factory** (`dataset_info.json` is here; image paths resolve against this folder):\n\n{lf_text}\n"
            "**ms-swift** (run from this folder: it resolves relative image paths against the current directory, "
            f"or set `ROOT_IMAGE_DIR` to this folder):\n\n```bash\n{' '.join(swift)}\n```\n")


def write_card(out: Path, cfg: Any, spec: Any, stats: dict) -> None:
    splits = list(stats["samples"])
    data_files = "\n".join(f"  - split: {s}\n    path: data/{s}-*.parquet" for s in splits)
    fam = get_family(cfg.box_format)
    fmt = fam.box_description(cfg.min_pixels, cfg.max_pixels)
    if not cfg.image_size:
        size = "original size"
    elif cfg.resize_mode == "aspect":  # the family's own geometry, told by the family from the sizes written
        written = {(int(w), int(h)) for s in splits for r in iter_rows(out, s) for w, h in r["image_sizes"]}
        size = fam.geometry_description(cfg.image_size, cfg.min_pixels, cfg.max_pixels, written)
    else:
        size = {"square": f"{cfg.image_size}×{cfg.image_size} px (aspect ratio NOT kept)",
                "longest": f"longest side {cfg.image_size} px, aspect ratio kept"}[cfg.resize_mode]
    n_max = stats["num_tokens"].get("max", 0)
    method = stats["length_method"]
    how = ("counted with the tokenizer given at build time (`tokenizer=`), image tokens by the processor rule"
           if method == "tokenizer" else
           "image tokens exact by the processor rule; text tokens **estimated** (no `tokenizer=` was given: an "
           "upper-bound heuristic, see `workbench/builders/instruct_length.py`)")
    dropped = (f"samples over `cutoff_len` {cfg.cutoff_len} dropped: {stats['dropped_over_cutoff']}"
               if method == "tokenizer" else
               "no sample was dropped for length (that needs exact counts: build with `tokenizer=PATH`)")
    learns, not_learns = LEARNS[cfg.mode]
    ans = stats["answers"]
    c = stats["counters"]
    counted = ", ".join(f"`{k}` {v}" for k, v in c.items() if k != "samples") or "none"
    text = f"""---
configs:
- config_name: default
  data_files:
{data_files}
---
# {cfg.dataset_name}

LeapVAD instruction data built by `workbench build instruct` (mode `{cfg.mode}`) from `{spec.name}`
(source `{spec.source}`). Splits are by episode/scene: {json.dumps(stats['samples'])}.

**What a model trained on it should learn**: {learns}.
**What it will not learn**: {not_learns}.

## Numbers (from `stats.json`)
* Answers: {ans['distinct']} distinct of {ans['total']}; the most frequent is {ans['most_frequent_share']:.1%}
  of all answers; {ans['distinct_templates']} distinct answer templates (refs, boxes and numbers blanked).
* Length: longest sample {n_max} tokens ({how}); {dropped}.
  Bad records skipped: {stats['bad']}.
* Counted while building: {counted}.
* Objects per category: {json.dumps(stats['objects_per_category'])}
* Images: {size}, `{cfg.image_ext}`; largest aspect-ratio change from the source {stats['aspect_error_max']:.2%}.
  Image tokens per sample: max {stats['image_tokens'].get('max', 0)} (built for a pixel cap of {cfg.max_pixels}:
  LLaMA-Factory `image_max_pixels: {cfg.max_pixels}`, ms-swift `--max_pixels {cfg.max_pixels}`).
* Boxes in the text: `<ref>In CAMERA, properties</ref><box>…</box>` with {fmt}.
  `{OBJECTS_COLUMN}` keeps every box model-agnostic: pixel `xyxy` on the **original** image plus its
  `image_size` [w, h], and `image_index` into `images`.

## Training on it
`cutoff_len` / `max_length` {stats['recommended_cutoff_len']} is above the longest sample; with a smaller one
LLaMA-Factory truncates silently (into image tokens) and ms-swift deletes the row.

{_commands(cfg, splits, stats['recommended_cutoff_len'])}
## Files
* `{'`, `'.join(f'{s}.jsonl' for s in splits)}`: `messages` (system?, user, assistant …) + `images` (paths relative
  to this folder, one `<image>` placeholder per image, in order), plus `{OBJECTS_COLUMN}`, `source`, lengths.
  Neither trainer reserves these extra names (ms-swift's own `objects` column is not used).
* `data/*.parquet`: the same rows for `datasets.load_dataset("<this folder>")`; `images` are relative paths
  (strings): `workbench.builders.instruct.load_instruct_dataset(dir, split)` resolves and decodes them.
* `stats.json`, `config.yaml` (the resolved build config: rebuild with `workbench build instruct --config`),
  `manifest.json` (sha256 of every file; `workbench.data.load_dataset_dir(dir)` checks it), `images/`;
  `shards/` is build state. All formats: `docs/formats.md` in the workbench.
"""
    write_bytes_atomic(out / "README.md", text.encode())
