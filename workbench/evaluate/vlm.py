"""``workbench eval vlm``: grounded scene understanding of the VLM (the slow system) on held-out instruction data.

The model (a VLM recipe's run folder, its ``model/``, an exported / merged folder, or a plain Qwen2.5-VL /
Qwen2-VL / InternVL checkpoint; a LoRA adapter is merged onto its local base) is loaded by the training
side's loader and answers each sample's prompt built as training builds it, with the processor settings it
was trained with (:mod:`workbench.evaluate.vlm_generate`): the row's messages up to the scored assistant
turn, with its images, through the processor's chat template, greedy. ``--predictions FILE`` (JSONL
``{"id": <sample id>, "prediction": <answer text>}``) scores answers produced elsewhere (vLLM on the cluster)
the same way, and no model is loaded.

**What is scored.** The last assistant turn of each row (``turns=last``, default): multi-view and multi-frame
rows have one; a DriveLM QA dialogue is answered after its earlier turns, given with their reference answers.
``turns=all`` scores every assistant turn, each after the reference history, as items ``ROW_ID#K`` (K: the
1-based assistant turn; rows with one turn too), also the ids a predictions file then uses.

**Reference objects** are parsed from the reference answer text with the same parser as the prediction
(:mod:`workbench.evaluate.grounding`), not taken from ``referred_objects``: the text is what the model learns
to write, so the reference answer given as a prediction scores exactly 1, and a DriveLM turn's reference is
that turn's objects (``referred_objects`` lists every object of the whole dialogue, questions included).
Each parsed reference object is checked against ``referred_objects`` (same camera, IoU >= 0.5:
``reference_check`` in results.json); box quantisation alone keeps IoU well above 0.5 on the built sets.

**Metrics.** Precision / recall / F1 of grounded objects (IoU >= ``iou_threshold``, one-to-one Hungarian per
camera and image; micro over objects), per camera and overall; ROUGE-L F-measure of the answer text with the
``rouge-score`` package (beta = 1, its default tokenizer: lower case, alphanumeric tokens, no stemming; the
pycocoevalcap ROUGE-L used by some captioning papers weights recall with beta = 1.2), mean over items, on
the full text (``rouge_l``) and with the box coordinates and tags removed (``rouge_l_no_boxes``); the
unparseable rate: items with malformed box text, or with no parseable ref + box where the reference has one;
mean generation latency per item (batch time / batch size).

Outputs in ``out``: ``results.json`` (``docs/formats.md``), ``report.md``, ``predictions.jsonl``.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from workbench.config import check
from workbench.data import InstructDataset, load_dataset_dir, parse_data_ref
from workbench.errors import ConfigError, LogError
from workbench.evaluate import grounding
from workbench.evaluate.vlm_generate import generate_answers
from workbench.fileio import iter_jsonl, write_json_atomic, write_jsonl_atomic, write_text_atomic

log = logging.getLogger(__name__)
ROUGE_BETA = 1.0  # rouge-score's F-measure (pycocoevalcap: 1.2)


@dataclass
class VLMEvalConfig:
    model: str = ""  # run folder or model folder (unused with predictions)
    data: str = ""  # INSTRUCT_DIR[:split] (default split val)
    out: str = ""
    predictions: str | None = None  # JSONL of answers produced elsewhere
    turns: Literal["last", "all"] = "last"  # assistant turns scored per row
    iou_threshold: float = 0.5
    max_examples: int = 0  # first N items (0: all)
    batch_size: int = 4
    max_new_tokens: int = 512
    # Qwen2/2.5-VL resize bounds: the trained ones (a workbench run/export; else the build's), the build's
    # (the frame of its qwen2.5-vl boxes) or the processor's own (workbench/evaluate/vlm_generate.py)
    processor_pixels: Literal["auto", "dataset", "model"] = "auto"
    device: str = "cpu"
    threads: int = 0  # torch CPU threads (0: default)

    def validate(self) -> None:
        if self.batch_size < 1 or self.max_new_tokens < 1:
            raise ConfigError("batch_size and max_new_tokens must be >= 1")
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ConfigError(f"iou_threshold must be in (0, 1], got {self.iou_threshold}")


@dataclass
class Item:
    id: str
    row: dict
    turn: int  # index into row["messages"] of the scored assistant message

    @property
    def prompt(self) -> list[dict]:
        return self.row["messages"][:self.turn]

    @property
    def reference(self) -> str:
        return self.row["messages"][self.turn]["content"]


def eval_items(rows: list[dict], turns: str) -> list[Item]:
    """The scored items of ``rows`` (module docstring)."""
    out = []
    for r in rows:
        answers = [i for i, m in enumerate(r["messages"]) if m["role"] == "assistant"]
        if turns == "last":
            out.append(Item(r["id"], r, answers[-1]))
        else:
            out += [Item(f"{r['id']}#{k}", r, i) for k, i in enumerate(answers, 1)]
    return out


def load_predictions(path: str, known: set[str]) -> dict[str, str]:
    """id -> answer text of a predictions JSONL; bad lines, unknown and duplicate ids raise LogError naming
    the file, line and field."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such predictions file")
    out: dict[str, str] = {}
    first_line: dict[str, int] = {}
    for lineno, row in iter_jsonl(p):
        where = {"file": str(p), "record": f"line {lineno}"}
        if not isinstance(row, dict):
            raise LogError(f"expected a JSON object, got {type(row).__name__}", **where)
        for key in ("id", "prediction"):
            if key not in row:
                raise LogError(f"missing {key!r}", **where, field=key)
        if not isinstance(row["prediction"], str):
            raise LogError(f"prediction must be a string, got {type(row['prediction']).__name__}", **where,
                           field="prediction")
        sid = str(row["id"])
        if sid not in known:
            hint = " (with turns=all the ids are ROW_ID#K)" if "#" not in sid and any("#" in k for k in known) else ""
            raise LogError(f"unknown sample id {sid!r}: not an item of the evaluated split{hint}", **where, field="id")
        if sid in out:
            raise LogError(f"duplicate id {sid!r} (first on line {first_line[sid]})", **where, field="id")
        out[sid], first_line[sid] = row["prediction"], lineno
    return out


_TAGS = re.compile(r"<box>(?:(?!</?box>).)*?</box>|</?ref>", re.S)


def strip_boxes(text: str) -> str:
    """The answer without box coordinates and ref tags (the ref text stays)."""
    return _TAGS.sub(" ", text)


def score_items(items: list[Item], answers: list[str], box_format: str, min_pixels: int, max_pixels: int,
                iou_threshold: float = 0.5, data_file: str | None = None) -> tuple[dict, list[dict]]:
    """(metrics, one record per item) of ``answers`` against the items' reference turns (``data_file``: where
    the rows come from, for errors)."""
    from rouge_score import rouge_scorer

    logging.getLogger("absl").setLevel(logging.WARNING)  # rouge-score logs its tokenizer choice at INFO
    scorer = rouge_scorer.RougeScorer(["rougeL"], use_stemmer=False)
    matches, records = [], []
    counts = {"malformed_boxes": 0, "unparseable": 0, "empty_predictions": 0, "reference_objects_checked": 0,
              "reference_objects_not_in_referred_objects": 0}
    rouge, rouge_nb = [], []
    for it, ans in zip(items, answers, strict=True):
        geo = grounding.SampleGeometry.of_row(it.row, box_format, min_pixels, max_pixels)
        pred, ref = grounding.parse_answer(ans, geo), grounding.parse_answer(it.reference, geo)
        if ref.malformed:
            raise LogError(f"the reference answer has {ref.malformed} malformed box(es) for box_format "
                           f"{box_format!r} (the manifest's)", file=data_file, record=it.id, field="messages")
        m = grounding.match(pred.objects, ref.objects, iou_threshold)
        matches.append(m)
        bad = pred.malformed > 0 or (bool(ref.objects) and not pred.objects)
        counts["malformed_boxes"] += pred.malformed
        counts["unparseable"] += bad
        counts["empty_predictions"] += not ans.strip()
        counts["reference_objects_checked"] += len(ref.objects)
        counts["reference_objects_not_in_referred_objects"] += _not_referred(ref.objects, it.row)
        rl = scorer.score(it.reference, ans)["rougeL"].fmeasure
        rl_nb = scorer.score(strip_boxes(it.reference), strip_boxes(ans))["rougeL"].fmeasure
        rouge.append(rl)
        rouge_nb.append(rl_nb)
        records.append({"id": it.id, "prediction": ans, "reference": it.reference, "unparseable": bad,
                        "malformed": pred.malformed, "predicted_objects": len(pred.objects),
                        "reference_objects": len(ref.objects), "matched": int(sum(c["tp"] for c in m.values())),
                        "rouge_l": rl})
    s = grounding.summarise(matches)
    n = len(items)
    o = s["overall"]
    metrics = {"n": n, "precision": o["precision"], "recall": o["recall"], "f1": o["f1"],
               "rouge_l": sum(rouge) / n if n else 0.0, "rouge_l_no_boxes": sum(rouge_nb) / n if n else 0.0,
               "rouge_beta": ROUGE_BETA, "unparseable_rate": counts["unparseable"] / n if n else 0.0,
               "per_camera": {c: {k: v[k] for k in ("precision", "recall", "f1", "matched", "predicted", "reference",
                                                    "mean_iou_matched")} for c, v in s["per_camera"].items()},
               "objects": {k: o[k] for k in ("matched", "predicted", "reference", "mean_iou_matched")},
               "counts": counts, "iou_threshold": iou_threshold}
    return metrics, records


def _not_referred(objs: list[grounding.GroundedObject], row: dict) -> int:
    """Parsed reference objects with no ``referred_objects`` entry of the same camera and image at IoU >= 0.5."""
    ro = row.get("referred_objects", [])
    miss = 0
    for o in objs:
        boxes = [r["xyxy"] for r in ro if r["camera"] == o.camera and r["image_index"] == o.image_index]
        if not boxes or grounding.iou_matrix([o.xyxy], boxes).max() < 0.5:
            miss += 1
    return miss


def evaluate_vlm(cfg: VLMEvalConfig) -> dict:
    """Score the model (or the predictions file) on ``cfg.data``; writes ``cfg.out``; returns results.json."""
    check(cfg)
    if not cfg.out:
        raise ConfigError("out: name the output folder")
    data_dir, split = parse_data_ref(cfg.data, "val")
    ds = load_dataset_dir(data_dir)
    if not isinstance(ds, InstructDataset):
        raise ConfigError(f"{data_dir}: a {ds.builder} build, not an instruction set (workbench build instruct)")
    conf = ds.config
    box_format = conf.get("box_format", "qwen2.5-vl")
    min_px, max_px = int(conf.get("min_pixels", 56 * 56)), int(conf.get("max_pixels", 448 * 448))
    items = eval_items(list(ds.rows(split)), cfg.turns)
    if cfg.max_examples:
        items = items[:cfg.max_examples]
    if not items:
        raise LogError(f"split {split!r} has no samples", file=str(ds.root / "manifest.json"))
    extra: dict = {"missing_predictions": 0, "missing_ids": [], "latency_s_per_sample": None, "model": None}
    if cfg.predictions:
        preds = load_predictions(cfg.predictions, {it.id for it in items})
        missing = [it.id for it in items if it.id not in preds]
        if missing:
            log.warning("%d of %d items have no prediction in %s (scored as empty answers), e.g. %s",
                        len(missing), len(items), cfg.predictions, missing[:3])
        answers = [preds.get(it.id, "") for it in items]
        extra.update(missing_predictions=len(missing), missing_ids=missing[:50])
    else:
        answers, gen_info = generate_answers(cfg, items, box_format, min_px, max_px, str(ds.root / "manifest.json"))
        extra.update(gen_info)
    metrics, records = score_items(items, answers, box_format, min_px, max_px, cfg.iou_threshold,
                                   str(ds.root / ds.manifest["splits"][split]))
    results = {**metrics, **extra, "data": str(ds.root), "split": split, "turns": cfg.turns,
               "box_format": box_format, "modes": sorted({it.row["mode"] for it in items})}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_jsonl_atomic(out / "predictions.jsonl", records)
    write_json_atomic(out / "results.json", results)
    write_text_atomic(out / "report.md", report_md(results, cfg))
    return results


def _f(v: float | None) -> str:
    return "" if v is None else f"{v:.3f}"


def report_md(r: dict, cfg: VLMEvalConfig) -> str:
    """The report: overall metrics, then one row per camera."""
    lat = r.get("latency_s_per_sample")
    o = r["objects"]
    lines = [f"# VLM grounding evaluation: {cfg.model or cfg.predictions}", "",
             f"Data `{r['data']}` split `{r['split']}`: {r['n']} items ({', '.join(r['modes'])}; turns={r['turns']}), "
             f"box format `{r['box_format']}`, IoU >= {r['iou_threshold']}, one-to-one (Hungarian) per camera.", "",
             "| metric | value |", "|---|---|",
             f"| precision | {r['precision']:.4f} |", f"| recall | {r['recall']:.4f} |", f"| F1 | {r['f1']:.4f} |",
             f"| objects matched / predicted / reference | {o['matched']} / {o['predicted']} / {o['reference']} |",
             f"| mean IoU of matched pairs | {_f(o['mean_iou_matched'])} |",
             f"| ROUGE-L F (beta {r['rouge_beta']:g}, rouge-score) | {r['rouge_l']:.4f} |",
             f"| ROUGE-L F without box coordinates | {r['rouge_l_no_boxes']:.4f} |",
             f"| unparseable rate | {r['unparseable_rate']:.4f} ({r['counts']['unparseable']} of {r['n']}) |",
             f"| malformed boxes | {r['counts']['malformed_boxes']} |",
             f"| missing predictions | {r['missing_predictions']} |"]
    if lat is not None:
        lines.append(f"| latency per item (batch {r['batch_size']}) | {lat:.3f} s |")
    lines += ["", "| camera | precision | recall | F1 | matched | predicted | reference | mean IoU |",
              "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {c} | {v['precision']:.4f} | {v['recall']:.4f} | {v['f1']:.4f} | {v['matched']} | {v['predicted']} | "
              f"{v['reference']} | {_f(v['mean_iou_matched'])} |" for c, v in r["per_camera"].items()]
    chk = r["counts"]
    lines += ["", f"Reference check: {chk['reference_objects_not_in_referred_objects']} of "
              f"{chk['reference_objects_checked']} objects parsed from the reference answers have no "
              "`referred_objects` entry at IoU >= 0.5 (should be 0).", "",
              "Per-item answers, parsed counts and ROUGE-L: `predictions.jsonl`."]
    return "\n".join(lines) + "\n"
