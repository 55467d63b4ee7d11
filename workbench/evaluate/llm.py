"""``workbench eval llm``: decision accuracy of the fast-system LLM on held-out SFT examples, and the value of
its memory.

The model (a ``fast_llm`` run folder, its ``model/``, or an exported / HF model folder) answers each example's
prompt in its own chat template (greedy); the shared parser reads ``## Reasoning … ## Decision X``. With
``--predictions FILE`` (JSONL ``{"id", "prediction"[, "setting"]}``) answers produced elsewhere (a vLLM server)
are scored the same way and no model is loaded.

**Memory ablation** (``evaluate/llm_memory.py``): the same model and queries with the user turn rebuilt from the
memory bank (``bank``, default the SFT folder's parent): ``k0`` no exemplars; ``tokens`` / ``text`` / ``ego`` the
top-k of the training split's exemplar pool by scene tokens (of ``--encoder RUN``, embedded here, or
``tokens=FILE.npy``; without either the setting is skipped and the report says so), by the all-MiniLM-L6-v2 text
embedding of D, by ego state; ``random`` k random memories; then each retrieval method on random subsets of
``memory_sizes`` memories (``tokens@90``, ``tokens@900``; ``memory_size.png`` plots accuracy against the size).
``k`` is the one the model was trained on (its ``workbench_model.json``), or 3 for a model trained without
memories or one that records none; ``k=N`` sets it. ``results.json`` says which (``ablation_k``,
``ablation_k_source``, ``trained_k``). The user turn is rebuilt in the prompt layout the rows' ``prompt_version``
names (``agent.prompts.layout_of``). Exemplars never come from the query's episode, at most one per episode (the
few-shot builder's retrieval; the same for random ones). Identical prompts are answered once (greedy decoding is
deterministic).

**Memory following** (``evaluate/llm_following.py``, ``following=true``, the default with a bank): the query's own
experience shown first, carrying the target decision (``own``) or the one a reflection would write instead
(``other``): how often the model takes a memory of its own scene over, what a reflected correction needs.

Outputs in ``out``: ``results.json`` (schema below), ``report.md``, ``confusion.png``, ``predictions.jsonl``::

    {"n", "accuracy", "majority_class_rate", "majority_class", "parse_failure_rate", "missing_predictions",
     "per_class": {"<ACTION>": {"precision", "recall", "support", "predicted"}},
     "confusion": {"rows", "cols", "matrix"}, "latency_ms": {"mean", "p95", "n", "batch_size"},
     "tokens_per_decision": float, "memory_ablation": {"<setting>": {"accuracy", "parse_failure_rate", "n",
     "method", "memory_size", "exemplar_vote_accuracy", "exemplar_agreement", "score_spread"} or {"skipped": reason}},
     "ablation_k", "ablation_k_source", "trained_k", "tokens" (the bank tokens used, or None),
     "memory_following": {"k", "base", "own": {...}, "other": {"n", "takeover_rate", "kept_rate",
                          "parse_failure_rate", "by_target": {"<ACTION>": {"n", "takeover_rate", "kept_rate"}}}}
                         or {"skipped": reason} or {} (following=false, or answers from a predictions file),
     "model", "data", "split", "prompt_version",
     "diagnostics": {"number_copy": {"rate", "numbers", "answers"},
                     "first_wrong_check": {"wrong", "by_check": {"<check label>": count},
                                           "top": [{"check", "teacher", "model", "count"}]},
                     "per_rule": {"<teacher rule_id>": {"n", "accuracy", "wrong": {"<predicted>": count}}}}}

``diagnostics`` (``evaluate/llm_diagnostics.py``): how many of the numbers each answer's R cites are in its
prompt (a model that stalled in training writes numbers of its own), for a checklist R the first check whose
verdict departs from the teacher's in each wrong decision, and the accuracy per rule of the teacher's table (from
the bank; absent without one).

Latency is measured per decision at batch size 1 on the first ``latency_examples`` queries (the runner's
case); the rest are generated in batches of ``batch_size``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from workbench.agent.memory import MemoryBank
from workbench.agent.prompts import prompt_messages, render_prompt
from workbench.agent.retrieval import TextEmbeddingKey
from workbench.data import parse_data_ref
from workbench.errors import ConfigError, LogError
from workbench.evaluate.decision_metrics import decision_of, plot_confusion, score
from workbench.evaluate.llm_diagnostics import diagnostics, report_lines
from workbench.evaluate.llm_following import PROBES, following_scores, probe_exemplars, probe_prompts
from workbench.evaluate.llm_following import report_lines as following_lines
from workbench.evaluate.llm_memory import (
    SETTINGS,
    ablation_settings,
    agreement,
    encoder_tokens,
    nested_subsets,
    plot_memory_size,
    pool_of,
    setting_prompts,
    skip_reason,
    vote_accuracy,
)
from workbench.fileio import iter_jsonl, write_json_atomic, write_jsonl_atomic, write_text_atomic
from workbench.train import sft_data
from workbench.train.llm import load_trained

log = logging.getLogger(__name__)
ABLATION_K = 3  # memories shown by the retrieval settings for a model trained without them


@dataclass
class LLMEvalConfig:
    model: str = ""  # run folder or model folder (unused with predictions)
    data: str = ""  # SFT_DIR[:split] (default split val)
    out: str = ""
    predictions: str | None = None  # JSONL of answers produced elsewhere
    bank: str | None = None  # memory bank folder for the ablation (default: the SFT folder's parent)
    ablation: list[str] = field(default_factory=lambda: list(SETTINGS))  # [] for none
    tokens: str | None = None  # scene tokens .npy aligned with bank.jsonl, for the tokens setting
    encoder: str | None = None  # scene-encoder run: embed the bank's frames here for the tokens setting
    memory_sizes: list[int] = field(default_factory=lambda: [90, 900])  # pool subsets per retrieval method
    following: bool = True  # the memory-following probes (module docstring)
    k: int | None = None  # memories per prompt in the retrieval settings (None: the model's trained k, see above)
    max_examples: int = 0  # N queries evenly spaced over the split, so every episode has its share (0: all)
    max_new_tokens: int = 320  # the analytic teacher's longest answers are ~310 scratch-tokenizer tokens (obstacle rules)
    batch_size: int = 8
    latency_examples: int = 32
    device: str = "cpu"
    threads: int = 0  # torch CPU threads (0: default; 1 on a shared machine, see RunConfig.threads)
    seed: int = 0

    def validate(self) -> None:
        bad = sorted(set(self.ablation) - set(SETTINGS))
        if bad:
            raise ConfigError(f"ablation: unknown setting(s) {bad}; known: {list(SETTINGS)}")
        if self.batch_size < 1:
            raise ConfigError("batch_size must be >= 1")
        if self.k is not None and self.k < 1:
            raise ConfigError(f"k must be >= 1 (the k0 setting shows none), got {self.k}")
        if any(n < 1 for n in self.memory_sizes):
            raise ConfigError(f"memory_sizes must be positive, got {self.memory_sizes}")
        if self.encoder and self.tokens:
            raise ConfigError("pass either encoder=RUN or tokens=FILE.npy, not both")


class Generator:
    """Greedy answers of a model for chat prompts, with per-call timing and generated-token counts."""

    def __init__(self, model, tok, max_new_tokens: int, device: str = "cpu"):
        self.model, self.tok, self.max_new, self.device = model, tok, max_new_tokens, device
        tok.padding_side = "left"
        self.cache: dict[str, tuple[str, int]] = {}

    def __call__(self, prompts: list[str]) -> tuple[list[str], list[int], float]:
        """(answers, generated tokens each, seconds) for rendered prompts."""
        import torch

        enc = self.tok(prompts, return_tensors="pt", padding=True, add_special_tokens=False).to(self.device)
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = self.model.generate(**enc, max_new_tokens=self.max_new, do_sample=False,
                                      eos_token_id=self.tok.eos_token_id, pad_token_id=self.tok.pad_token_id)
        seconds = time.perf_counter() - t0
        gen = out[:, enc["input_ids"].shape[1]:].tolist()
        eos = self.tok.eos_token_id
        lengths = [(g.index(eos) + 1) if eos in g else len(g) for g in gen]
        texts = [self.tok.decode(g[:n], skip_special_tokens=True) for g, n in zip(gen, lengths, strict=True)]
        return texts, lengths, seconds

    def answer_all(self, prompts: list[str], batch_size: int, latency_n: int = 0) -> tuple[list[str], list[int], list]:
        """Answers for every prompt (cached by prompt text); latencies of the first ``latency_n`` at batch 1."""
        latency = []
        todo = [p for p in dict.fromkeys(prompts) if p not in self.cache]
        for p in todo[:latency_n]:
            (text,), (n,), s = self([p])
            self.cache[p] = (text, n)
            latency.append(s)
        rest = todo[latency_n:]
        for s in range(0, len(rest), batch_size):
            chunk = rest[s:s + batch_size]
            texts, lens, _ = self(chunk)
            self.cache.update({p: (t, n) for p, t, n in zip(chunk, texts, lens, strict=True)})
        return [self.cache[p][0] for p in prompts], [self.cache[p][1] for p in prompts], latency


def load_predictions(path: str) -> dict[tuple[str, str], str]:
    """(setting, id) -> answer text; rows without a setting belong to the main setting ("")."""
    out = {}
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: no such predictions file")
    for lineno, row in iter_jsonl(p):
        for key in ("id", "prediction"):
            if key not in row:
                raise LogError(f"missing {key!r}", file=str(p), record=f"line {lineno}", field=key)
        if not isinstance(row["prediction"], str):
            raise LogError("prediction must be a string", file=str(p), record=f"line {lineno}", field="prediction")
        out[(str(row.get("setting", "")), str(row["id"]))] = row["prediction"]
    return out


def ablation_k(requested: int | None, trained_k: int | None) -> tuple[int, str]:
    """(k of the retrieval settings, where it came from)."""
    if requested is not None:
        return requested, "requested"
    if trained_k:
        return int(trained_k), "model"
    return ABLATION_K, ("default (the model was trained at k=0)" if trained_k == 0 else
                        "default (the model records no k)")


def evaluate_llm(cfg: LLMEvalConfig) -> dict:
    """Score the model (or the predictions file) on ``cfg.data``; writes ``cfg.out``; returns results.json."""
    if not cfg.out:
        raise ConfigError("out: name the output folder")
    data_dir, split = parse_data_ref(cfg.data, "val")
    rows = sft_data.load_sft_rows(data_dir, split)
    if 0 < cfg.max_examples < len(rows):  # rows are in episode order: the first N would be a few episodes
        step = len(rows) / cfg.max_examples
        rows = [rows[int(i * step)] for i in range(cfg.max_examples)]
    targets = sft_data.target_decisions(rows, sft_data.sft_file(data_dir, split))
    sft_root = sft_data.sft_file(data_dir, split).parent
    bank_dir = Path(cfg.bank) if cfg.bank else sft_root.parent
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    pred_rows, results = [], {}
    if cfg.predictions:
        preds = load_predictions(cfg.predictions)
        answers = [preds.get(("", r["id"])) for r in rows]
        results = {"missing_predictions": sum(a is None for a in answers), "latency_ms": None,
                   "tokens_per_decision": None, "model": None, "trained_k": None, "memory_following": {}}
        ablation = {}
        for s in cfg.ablation:
            got = [preds.get((s, r["id"])) for r in rows]
            if any(g is not None for g in got):
                m = score(targets, [decision_of(g) for g in got])
                ablation[s] = {"accuracy": m["accuracy"], "parse_failure_rate": m["parse_failure_rate"], "n": m["n"]}
            else:
                ablation[s] = {"skipped": "no predictions with this setting in the file"}
        pred_rows = [{"id": r["id"], "setting": "", "prediction": a, "target": t}
                     for r, a, t in zip(rows, answers, targets, strict=True)]
    else:
        import torch

        before = torch.get_num_threads()
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        try:
            answers, ablation, results, pred_rows = _generate_all(cfg, rows, targets, bank_dir)
        finally:
            torch.set_num_threads(before)
    predicted = [decision_of(a) for a in answers]
    main = score(targets, predicted)
    prompts = ["\n".join(m["content"] for m in prompt_messages(r)) for r in rows]
    k, k_source = ablation_k(cfg.k, results.get("trained_k"))
    results = {**main, **results, "memory_ablation": ablation, "ablation_k": k, "ablation_k_source": k_source,
               "data": str(data_dir), "split": split,
               "prompt_version": sft_data.prompt_version(rows),
               "diagnostics": diagnostics(rows, prompts, answers, targets, predicted, bank_dir)}
    plot_confusion(main["confusion"], out / "confusion.png", f"{Path(cfg.model or cfg.predictions).name} on {split}")
    results["memory_size_plot"] = "memory_size.png" if plot_memory_size(ablation, out / "memory_size.png") else None
    write_jsonl_atomic(out / "predictions.jsonl", pred_rows)
    write_json_atomic(out / "results.json", results)
    write_text_atomic(out / "report.md", report_md(results, cfg))
    return results


def _generate_all(cfg: LLMEvalConfig, rows: list[dict], targets: list[str], bank_dir: Path):
    if not cfg.model:
        raise ConfigError("model: name a run folder or model folder (or pass predictions=FILE)")
    model, tok, info = load_trained(cfg.model, cfg.device)
    k, _ = ablation_k(cfg.k, info.get("k"))
    gen = Generator(model, tok, cfg.max_new_tokens, cfg.device)
    prompts = [render_prompt(tok, prompt_messages(r)) for r in rows]
    answers, lengths, latency = gen.answer_all(prompts, cfg.batch_size, cfg.latency_examples)
    pred_rows = [{"id": r["id"], "setting": "", "prediction": a, "target": t, "exemplar_ids": r.get("exemplar_ids")}
                 for r, a, t in zip(rows, answers, targets, strict=True)]
    # one read of the bank (~10 MB for a real one) serves the ablation and the probes
    bank = None if skip_reason("k0", bank_dir, None) else MemoryBank.load(bank_dir)
    ablation, tokens = _ablation(cfg, rows, targets, bank_dir, bank, k, gen, tok, pred_rows)
    following = (_following(cfg, rows, targets, bank_dir, bank, k, tokens, gen, tok, pred_rows)
                 if cfg.following else {})
    ms = np.asarray(latency) * 1000
    results = {"missing_predictions": 0, "model": info.get("path"), "trained_k": info.get("k"), "tokens": tokens,
               "memory_following": following,
               "latency_ms": {"mean": float(ms.mean()) if len(ms) else None,
                              "p95": float(np.percentile(ms, 95)) if len(ms) else None, "n": len(ms), "batch_size": 1},
               "tokens_per_decision": float(np.mean(lengths)) if lengths else 0.0}
    return answers, ablation, results, pred_rows


def _ablation(cfg: LLMEvalConfig, rows: list[dict], targets: list[str], bank_dir: Path, bank: MemoryBank | None,
              k: int, gen: Generator, tok, pred_rows: list[dict]) -> tuple[dict, str | None]:
    """The memory-ablation table (``llm_memory``); appends each setting's answers to ``pred_rows``."""
    ablation: dict = {}
    methods = [m for m in SETTINGS if m in cfg.ablation]
    tokens = cfg.tokens
    reasons = {m: skip_reason(m, bank_dir, tokens or cfg.encoder) for m in methods}
    if not methods or all(reasons.values()) or bank is None:
        return {m: {"skipped": reasons[m]} for m in methods}, tokens
    if cfg.encoder and not reasons.get("tokens", "x"):
        tokens = encoder_tokens(cfg.encoder, bank_dir, Path(cfg.out))
    pool = pool_of(bank)
    subsets = nested_subsets(pool, [n for n in cfg.memory_sizes if n < len(pool)], cfg.seed)
    layout = sft_data.prompt_layout(rows, cfg.data)  # the layout the rows (and so the model) were made with
    text_key = TextEmbeddingKey() if "text" in methods and not reasons["text"] else None
    for st in ablation_settings(methods, cfg.memory_sizes, len(pool)):
        if reasons[st.method]:
            ablation[st.name] = {"skipped": reasons[st.method]}
            continue
        rows_pool = pool if st.memory_size is None else subsets[st.memory_size]
        msgs, ex_ids, info = setting_prompts(rows, st, bank, layout, k, tokens=tokens, pool_rows=rows_pool,
                                             seed=cfg.seed, text_key=text_key)
        got, _, _ = gen.answer_all([render_prompt(tok, m) for m in msgs], cfg.batch_size)
        m = score(targets, [decision_of(g) for g in got])
        shown = st.method != "k0"
        ablation[st.name] = {"accuracy": m["accuracy"], "parse_failure_rate": m["parse_failure_rate"], "n": m["n"],
                             "method": st.method, "memory_size": len(rows_pool) if shown else 0,
                             "exemplar_vote_accuracy": vote_accuracy(ex_ids, targets, bank) if shown else None,
                             "exemplar_agreement": agreement(ex_ids, targets, bank) if shown else None,
                             "score_spread": info.get("score_spread")}
        pred_rows += [{"id": r["id"], "setting": st.name, "prediction": g, "target": t, "exemplar_ids": e}
                      for r, g, t, e in zip(rows, got, targets, ex_ids, strict=True)]
        log.info("ablation %s: accuracy %.3f", st.name, m["accuracy"])
    return ablation, tokens


def _following(cfg: LLMEvalConfig, rows: list[dict], targets: list[str], bank_dir: Path, bank: MemoryBank | None,
               k: int, tokens: str | None, gen: Generator, tok, pred_rows: list[dict]) -> dict:
    """The memory-following probes (``llm_following``); appends their answers to ``pred_rows``. ``bank`` is None
    when there is none to read (the caller's ``skip_reason``)."""
    if bank is None:
        return {"skipped": skip_reason("k0", bank_dir, None)}
    layout = sft_data.prompt_layout(rows, cfg.data)
    out: dict = {"k": k, "base": "tokens" if tokens else "random"}
    ex_ids = probe_exemplars(rows, bank, layout, k, tokens=tokens, pool_rows=pool_of(bank), seed=cfg.seed)
    for probe in PROBES:
        msgs, shown = probe_prompts(rows, targets, bank, layout, k, probe, tokens=tokens, pool_rows=[],
                                    exemplar_ids=ex_ids)
        got, _, _ = gen.answer_all([render_prompt(tok, m) for m in msgs], cfg.batch_size)
        out[probe] = following_scores(targets, shown, got)
        pred_rows += [{"id": r["id"], "setting": f"following:{probe}", "prediction": g, "target": t, "shown": s}
                      for r, g, t, s in zip(rows, got, targets, shown, strict=True)]
        log.info("memory following %s: takes over %.3f", probe, out[probe]["takeover_rate"])
    return out


def report_md(r: dict, cfg: LLMEvalConfig) -> str:
    lat = r.get("latency_ms") or {}
    lines = [f"# Fast-system LLM evaluation: {cfg.model or cfg.predictions}", "",
             f"Data `{r['data']}` split `{r['split']}` ({r['n']} examples, prompt {r['prompt_version']}).", "",
             "| metric | value |", "|---|---|",
             f"| decision accuracy | {r['accuracy']:.3f} |",
             f"| majority-class rate ({r['majority_class']}) | {r['majority_class_rate']:.3f} |",
             f"| parse-failure rate | {r['parse_failure_rate']:.3f} |",
             f"| missing predictions | {r['missing_predictions']} |"]
    if lat.get("mean") is not None:
        lines += [f"| latency per decision, mean / p95 (batch 1, n={lat['n']}) | {lat['mean']:.0f} / "
                  f"{lat['p95']:.0f} ms |", f"| tokens generated per decision | {r['tokens_per_decision']:.1f} |"]
    lines += ["", "| action | precision | recall | support | predicted |", "|---|---|---|---|---|"]
    lines += [f"| {a} | {c['precision']:.3f} | {c['recall']:.3f} | {c['support']} | {c['predicted']} |"
              for a, c in r["per_class"].items()]
    lines += ["", "## Memory ablation (same model, same queries; exemplars never from the query's episode)", "",
              f"Retrieval settings show k = {r['ablation_k']} memories ({r['ablation_k_source']}; the model was "
              f"trained at k = {r.get('trained_k')}).", "",
              "| setting | memories | accuracy | parse-failure rate | n | exemplar-vote accuracy | exemplar agreement "
              "| score spread |", "|---|---|---|---|---|---|---|---|",
              f"| as built (the SFT file's prompts) | | {r['accuracy']:.3f} | {r['parse_failure_rate']:.3f} | {r['n']} "
              "| | | |"]

    def num(x):
        return "" if x is None else f"{x:.3f}"

    for s, v in r["memory_ablation"].items():
        if "skipped" in v:
            lines.append(f"| {s} | | skipped: {v['skipped']} | | | | | |")
            continue
        sp = v.get("score_spread") or {}
        spread = "" if sp.get("spread") is None else f"{sp['spread']:.3f}{' (flat)' if sp.get('flagged') else ''}"
        lines.append(f"| {s} | {v.get('memory_size', '')} | {v['accuracy']:.3f} | {v['parse_failure_rate']:.3f} | "
                     f"{v['n']} | {num(v.get('exemplar_vote_accuracy'))} | {num(v.get('exemplar_agreement'))} | "
                     f"{spread} |")
    lines += ["", "Exemplar vote: answering with the majority decision of the retrieved exemplars alone (no LLM). "
              "Exemplar agreement: the share of retrieved exemplars whose decision is the query's. Score spread: "
              "mean top-k similarity minus the median similarity to the pool ((flat): under 0.01, the key does "
              "not tell memories apart)."]
    if r.get("memory_size_plot"):
        lines += ["", "![accuracy against memory size](memory_size.png)"]
    lines += following_lines(r.get("memory_following") or {})
    lines += report_lines(r.get("diagnostics") or {})
    lines += ["", "Confusion matrix: `confusion.png` (rows: target, columns: predicted, INVALID = no parseable "
              "decision). Answers: `predictions.jsonl`."]
    return "\n".join(lines) + "\n"
