"""Fast-system SFT examples in ``messages`` format, with retrieved experiences as few-shot examples.

One example per usable experience (decision present, outcome ``ok`` unless ``include_accidents``)::

    {"id": ..., "split": "train"|"val", "prompt_version": "fast-v4", "exemplar_ids": [...], "exemplar_scores": [...],
     "messages": [{"role": "system", "content": system_prompt(layout)},
                  {"role": "user", "content": <k retrieved experiences> + <current D> + <ego state>},
                  {"role": "assistant", "content": "## Reasoning\\n...\\n## Decision\\n<ACTION>"}]}

``FewShotConfig.layout`` picks the prompt layout (``agent.prompts``): ``compact`` (default, version ``fast-v4``:
short system prompt, exemplars as D + decision) or ``paper`` (``fast-v4-paper``: LeapAD's, every rule in the system
prompt, exemplars with D, ego state, R and S; for the Qwen LoRA recipes).

``FewShotConfig.k_zero_share`` (default 0.3): that share of the queries gets a prompt without exemplars, the
rest k of them; which ones is decided by a hash of the query id (``zero_shot``), so rebuilds choose the same rows.
A k=0 row has ``exemplar_ids == []``. A model trained on the mix reads both prompts (one trained at k = 0 alone
does not parse k = 3 prompts).

Exemplars come only from the **training split** of the bank (``pool_splits``), never from the query's own episode (so never
the sample itself), at most one per episode (``one_per_episode``), and never have a failed teacher or an accident
outcome. The memory the slow system corrected is what retrieval shows: a verified reflection record
(``origin="reflection"``) is in the pool, the original it corrects and unverified reflections are not
(:func:`exemplar_pool`). Retrieval uses the key of
``FewShotConfig.key`` (see ``workbench.agent.retrieval.make_key``: scene tokens, else all-MiniLM-L6-v2 on D, else ego state).
Files: ``sft/train.jsonl``, ``sft/val.jsonl``, ``sft/dataset_info.json`` (LLaMA-Factory, sharegpt),
``sft/config.yaml``.

Cost: with the text key, embedding the distinct descriptions is the slow step of ``workbench build memory``
(it runs in the main process, after the parallel bank build, and does not scale with ``workers``). Measured
with ``workbench bench build-memory --fewshot text``: about 30 descriptions per CPU-second (≈ 60/s on two free
cores, so 20k distinct descriptions take about 5–6 min; 20–25/s on a loaded machine), against thousands of
records/s for the bank itself. Repeated descriptions are embedded once, and ``export_leapad=true`` re-uses the
vectors. For quick iterations use ``fewshot.key=ego`` (no model, seconds) or scene tokens (``fewshot.tokens``).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from workbench.agent.memory import Experience, MemoryBank, usable
from workbench.agent.memory_config import FewShotConfig
from workbench.agent.prompts import prompt_version, sft_example
from workbench.agent.retrieval import Retriever, TextEmbeddingKey, group_of, make_key, score_spread
from workbench.builders.memory.quality import fewshot_agreement
from workbench.config import save_config
from workbench.fileio import write_jsonl_atomic


def zero_shot(query_id: str, k_zero_share: float) -> bool:
    """Whether the query ``query_id`` gets a prompt without exemplars: a uniform value in [0, 1) hashed from the id
    (sha256, not Python's salted ``hash``) below ``k_zero_share``."""
    u = int.from_bytes(hashlib.sha256(query_id.encode("utf-8")).digest()[:8], "big") / 2.0**64
    return u < k_zero_share


def exemplar_pool(bank: MemoryBank, splits: list[str]) -> list[int]:
    """Bank rows that may be shown as exemplars: usable experiences of ``splits``, without unverified reflection
    records and without the originals a verified reflection corrects (their decision was the wrong one)."""
    corrected = {e.extras.get("reflection_of") for e in bank.experiences
                 if e.origin == "reflection" and e.extras.get("verified", True)}
    return [i for i, e in enumerate(bank.experiences)
            if e.split in splits and usable(e) and e.id not in corrected
            and not (e.origin == "reflection" and not e.extras.get("verified", True))]


def retrieve_fewshot(bank: MemoryBank, queries: list[Experience], cfg: FewShotConfig, *,
                     text_key: TextEmbeddingKey | None = None, info: dict | None = None,
                     pool_rows: list[int] | None = None) -> list[tuple[list[int], list[float]]]:
    """For each query, (bank row indices of its exemplars, scores); see the module docstring for exclusions.
    ``text_key``: the text key to embed with when the text key is chosen (keeps its vectors for the caller);
    ``pool_rows``: retrieve from these bank rows only (a memory-size ablation's subset of :func:`exemplar_pool`);
    ``info`` (when given) receives ``key`` (the name of the retrieval key used), ``pool_size`` and
    ``score_spread`` (``agent.retrieval.score_spread`` of the retrieved scores)."""
    if cfg.tokens is not None:
        bank.attach_tokens(np.load(cfg.tokens))  # rows aligned with bank.jsonl
    key = make_key(cfg.key, bank.tokens, batch_size=cfg.batch_size, text_key=text_key)
    if pool_rows is None:
        pool_rows = exemplar_pool(bank, cfg.pool_splits)
    if info is not None:
        info.update(key=key.name, pool_size=len(pool_rows))
    if not pool_rows or cfg.k == 0:
        return [([], []) for _ in queries]
    # Embed every experience once (train queries are also pool rows; text embedding is the slow part).
    pos = {id(e): k for k, e in enumerate(bank.experiences)}
    need = sorted(set(pool_rows) | {pos[id(q)] for q in queries if id(q) in pos})
    extra = [q for q in queries if id(q) not in pos]  # queries that are not in the bank
    vecs = key.vectors([bank.experiences[i] for i in need] + extra)
    row_of = {i: k for k, i in enumerate(need)}
    pool = [bank.experiences[i] for i in pool_rows]
    retriever = Retriever(vecs[[row_of[i] for i in pool_rows]], [group_of(e) for e in pool], [e.id for e in pool],
                          backend=cfg.backend)
    extra_row = {id(q): len(need) + k for k, q in enumerate(extra)}
    qvecs = vecs[[row_of[pos[id(q)]] if id(q) in pos else extra_row[id(q)] for q in queries]]
    qgroups = [group_of(e) for e in queries]
    idx, sc = retriever.search(qvecs, cfg.k, qgroups, [e.id for e in queries], distinct_groups=cfg.one_per_episode)
    if info is not None:
        info["score_spread"] = score_spread(sc, retriever.median_similarity(qvecs, qgroups))
    out = []
    for r in range(len(queries)):
        keep = [(pool_rows[j], float(s)) for j, s in zip(idx[r], sc[r], strict=True) if j >= 0]
        out.append(([j for j, _ in keep], [s for _, s in keep]))
    return out


def build_fewshot(bank: MemoryBank, out_dir: str | os.PathLike, cfg: FewShotConfig | None = None, *,
                  text_key: TextEmbeddingKey | None = None) -> dict:
    """Write the SFT examples of ``bank`` into ``out_dir`` (atomically per file); returns counts and the
    ``prompt_version`` (also in every example)."""
    cfg = cfg or FewShotConfig()
    cfg.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    queries = [e for e in bank.experiences if usable(e, cfg.include_accidents)]
    used: dict = {}
    found = retrieve_fewshot(bank, queries, cfg, text_key=text_key, info=used)
    by_split: dict[str, list[dict]] = {}
    short = zero = 0
    for q, (rows, scores) in zip(queries, found, strict=True):
        if cfg.k > 0 and zero_shot(q.id, cfg.k_zero_share):
            rows, scores = [], []  # chosen k=0 (not counted as fewer_than_k)
            zero += 1
        else:
            short += int(len(rows) < cfg.k)
        exemplars = [bank.experiences[j] for j in rows]
        by_split.setdefault(q.split, []).append(sft_example(q, exemplars, scores, cfg.layout))
    info = {}
    for split, rows in by_split.items():
        write_jsonl_atomic(out / f"{split}.jsonl", rows)
        info[f"fastsys_{split}"] = {
            "file_name": f"{split}.jsonl", "formatting": "sharegpt", "columns": {"messages": "messages"},
            "tags": {"role_tag": "role", "content_tag": "content", "user_tag": "user", "assistant_tag": "assistant",
                     "system_tag": "system"}}
    (out / "dataset_info.json").write_text(json.dumps(info, indent=1))
    save_config(cfg, out / "config.yaml")
    # Do the exemplars share the query's decision? (per retrieval key; the only key of this build)
    agree = fewshot_agreement(queries, [[bank.experiences[j] for j in rows] for rows, _ in found])
    shown = [bank.experiences[j] for rows, _ in found for j in rows]
    return {"examples": {s: len(r) for s, r in sorted(by_split.items())}, "k": cfg.k, "fewer_than_k": short,
            "k_zero_share": cfg.k_zero_share, "zero_shot": zero, "one_per_episode": cfg.one_per_episode,
            "prompt_version": prompt_version(cfg.layout), "layout": cfg.layout,
            "skipped_queries": len(bank) - len(queries), "key": used.get("key"), "pool_size": used.get("pool_size"),
            "score_spread": used.get("score_spread"),
            "reflection_exemplars": sum(e.origin == "reflection" for e in shown),
            "exemplar_decisions": {used.get("key") or cfg.key: agree}}
