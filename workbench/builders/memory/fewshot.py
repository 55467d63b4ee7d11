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

``FewShotConfig.same_scene_share`` (default 0.2): that share of the k>0 **training** rows (another hash of the id,
:func:`same_scene`) shows the query's own experience as the first exemplar (score 1.0), then k-1 retrieved ones;
every verified reflection correction of the training split is shown so. It is what the closed loop shows after a
reflection: the corrected memory of the very scene the ego is in, retrieved first. A model that has only read
other episodes' exemplars decides from D and does not take over that memory's decision. The validation rows keep
other episodes' exemplars only (``stats["same_scene"]`` counts the rows).

``FewShotConfig.same_scene_override_share`` (default 0, off): that share of the same-scene rows (a third hash; never
a correction's) shows the own memory with **the more cautious decision a reflection writes**
(:data:`OVERRIDE_DECISION`: AC / IDLE -> DC, LCL / LCR -> IDLE, DC -> STOP; a STOP row is never overridden) and asks
for it, answered "Experience 1 is this very scene, decided X: …". Where the own memory agrees with D, D alone gives
the answer and nothing in the row needs the memory; these rows do. Only slowing down, stopping and abandoning a lane
change are shown: decisions every scene allows, where another could be impossible (a lane change into no lane) or
unsafe (keeping speed 4 m behind a lead). The row carries ``"override_of": <the experience's own decision>``;
``stats["same_scene_override"]`` counts them. ``eval llm``'s memory-following probe measures whether a model
learnt to take the memory over (the CPU recipe does not: docs/results.md).

``FewShotConfig.min_class_share`` (default 0.03): the training rows are sampled per class so that every decision is
at least that share of ``train.jsonl``: the rows of a rarer decision are repeated the fewest whole times that lift
it there (:func:`class_repeats`, at most :data:`MAX_CLASS_REPEAT` times; each copy is its original row with
``"repeat": 1, 2, ...`` added, right after it), the others once. On a driving mix lane changes to the right are
about 2 % of the frames, so without it the model would rarely see them. ``stats["train_classes"]`` has the
histogram before and after, the repeats, and any decision still below the share (absent, or past the cap). The
validation rows are never sampled.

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

import dataclasses
import hashlib
import json
import math
import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from workbench.agent.memory import Experience, MemoryBank, usable
from workbench.agent.memory_config import FewShotConfig
from workbench.agent.prompts import prompt_version, sft_example
from workbench.agent.retrieval import Retriever, TextEmbeddingKey, group_of, make_key, score_spread
from workbench.agent.vocabulary import ACTION_WORDS
from workbench.builders.memory.quality import fewshot_agreement
from workbench.config import save_config
from workbench.fileio import write_jsonl_atomic
from workbench.logs.schema import META_ACTIONS

# A decision's training rows are repeated at most this often: past it, copies of a few frames would teach those
# frames rather than the decision (the decision stays below the share, said in the stats).
MAX_CLASS_REPEAT = 8


def _hashed_unit(text: str) -> float:
    """A uniform value in [0, 1) hashed from ``text`` (sha256, not Python's salted ``hash``)."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "big") / 2.0**64


def zero_shot(query_id: str, k_zero_share: float) -> bool:
    """Whether the query ``query_id`` gets a prompt without exemplars: :func:`_hashed_unit` of the id below
    ``k_zero_share``."""
    return _hashed_unit(query_id) < k_zero_share


def _correction(e: Experience) -> bool:
    return e.origin == "reflection" and bool(e.extras.get("verified", True))


def same_scene(query: Experience, same_scene_share: float) -> bool:
    """Whether a k>0 training row of ``query`` shows the query's own experience first: always for a verified
    reflection correction (the scene the runner's reflection makes retrieval find; such a row is never made k=0),
    else, for a row not chosen k=0, when a hash of the id (independent of :func:`zero_shot`'s) is below
    ``same_scene_share``."""
    return _correction(query) or _hashed_unit(f"{query.id}#same-scene") < same_scene_share


#: The more cautious decision an override row shows instead of the experience's own (module docstring).
OVERRIDE_DECISION = {"AC": "DC", "IDLE": "DC", "LCL": "IDLE", "LCR": "IDLE", "DC": "STOP"}


def override_decision(query: Experience, share: float) -> str | None:
    """The decision a same-scene row of ``query`` shows and asks for instead of its own, or None (module
    docstring): for a hashed ``share`` of the rows, :data:`OVERRIDE_DECISION`; never for a correction."""
    if _correction(query) or query.decision not in OVERRIDE_DECISION or _hashed_unit(f"{query.id}#override") >= share:
        return None
    return OVERRIDE_DECISION[query.decision]


def overridden(query: Experience, decision: str) -> tuple[Experience, Experience]:
    """(the query as its override row answers it, the own memory the row shows first), both deciding
    ``decision``; the memory's R (shown in layouts that show R) states the decision, the answer's R that a
    memory of this very scene decides it."""
    words = ACTION_WORDS[decision]
    memory = dataclasses.replace(query, decision=decision,
                                 reasoning=f"In this scene the decision is {decision} ({words}).")
    answer = dataclasses.replace(query, decision=decision, reasoning=(
        f"Experience 1 is this very scene, decided {decision}: a memory of the scene I am in outweighs what its "
        f"description alone suggests. Therefore I should {words} ({decision})."))
    return answer, memory


def class_repeats(decisions: Sequence[str], min_share: float, max_repeat: int = MAX_CLASS_REPEAT) -> dict[str, int]:
    """Whole repeats per decision so that each is at least ``min_share`` of the repeated rows: the least fixed
    point of r_d = ceil(min_share * total / n_d) from r = 1 (repeating one decision grows the total the others
    are measured against), each at most ``max_repeat``; decisions already at the share keep 1."""
    counts = Counter(decisions)
    reps = dict.fromkeys(counts, 1)
    if min_share <= 0:
        return dict(sorted(reps.items()))
    while True:
        total = sum(reps[d] * n for d, n in counts.items())
        # round() first: 0.07 * 100 / 7 is 1.0000000000000002 in floating point, one repeat and not two
        new = {d: min(max_repeat, max(reps[d], math.ceil(round(min_share * total / n, 9)))) for d, n in counts.items()}
        if new == reps:
            return dict(sorted(reps.items()))
        reps = new


def _class_histogram(counts: Counter, min_share: float) -> dict:
    n = sum(counts.values())
    shares = {a: round(counts.get(a, 0) / n, 4) if n else 0.0 for a in META_ACTIONS}
    return {"rows": n, "counts": {a: counts.get(a, 0) for a in META_ACTIONS}, "shares": shares,
            "below_min": [a for a in META_ACTIONS if n and counts.get(a, 0) / n < min_share]}


def sample_train_rows(rows: list[dict], decisions: list[str], min_share: float) -> tuple[list[dict], dict]:
    """(training rows with each rare decision's rows repeated, ``stats["train_classes"]``): see
    :func:`class_repeats` and the module docstring."""
    reps = class_repeats(decisions, min_share)
    out = [r if k == 0 else {**r, "repeat": k} for r, d in zip(rows, decisions, strict=True) for k in range(reps[d])]
    before = Counter(decisions)
    after = Counter({d: n * reps[d] for d, n in before.items()})
    return out, {"min_share": min_share, "max_repeat": MAX_CLASS_REPEAT,
                 "repeats": {d: r for d, r in reps.items() if r > 1},
                 "before": _class_histogram(before, min_share), "after": _class_histogram(after, min_share)}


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
    train_decisions: list[str] = []
    short = zero = own = overrides = 0
    for q, (rows, scores) in zip(queries, found, strict=True):
        exemplars = [bank.experiences[j] for j in rows]
        train = cfg.k > 0 and q.split == "train"
        override_of = None
        if cfg.k > 0 and zero_shot(q.id, cfg.k_zero_share) and not (train and _correction(q)):
            exemplars, scores = [], []  # chosen k=0 (not counted as fewer_than_k)
            zero += 1
        elif train and same_scene(q, cfg.same_scene_share):
            # the query's own experience first, as a memory of this very scene is retrieved (similarity 1)
            mine, other = q, override_decision(q, cfg.same_scene_override_share)
            if other is not None:
                override_of, (q, mine) = q.decision, overridden(q, other)
                overrides += 1
            exemplars, scores = [mine, *exemplars[:cfg.k - 1]], [1.0, *scores[:cfg.k - 1]]
            own += 1
        else:
            short += int(len(rows) < cfg.k)
        row = sft_example(q, exemplars, scores, cfg.layout)
        if override_of is not None:
            row["override_of"] = override_of
        by_split.setdefault(q.split, []).append(row)
        if q.split == "train":
            train_decisions.append(q.decision)
    classes = None
    if "train" in by_split:
        by_split["train"], classes = sample_train_rows(by_split["train"], train_decisions, cfg.min_class_share)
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
            "same_scene_share": cfg.same_scene_share, "same_scene": own,
            "same_scene_override_share": cfg.same_scene_override_share, "same_scene_override": overrides,
            "prompt_version": prompt_version(cfg.layout), "layout": cfg.layout,
            "skipped_queries": len(bank) - len(queries), "key": used.get("key"), "pool_size": used.get("pool_size"),
            "score_spread": used.get("score_spread"),
            "train_classes": classes, "reflection_exemplars": sum(e.origin == "reflection" for e in shown),
            "exemplar_decisions": {used.get("key") or cfg.key: agree}}
