"""Fast-system SFT rows (``workbench build memory --fewshot``: ``OUT/sft/{split}.jsonl``) and the
prompt/completion view the LLM recipe trains on.

A row is ``{"id", "split", "prompt_version", "exemplar_ids", "messages": [system?, user, assistant]}``
(see ``workbench/builders/memory/fewshot.py``). :func:`load_sft_rows` reads one split strictly (errors name
file, line and field). :func:`balance_repeats` repeats the rarer decisions' rows (square-root class balancing).

**Loss on the answer only, with any chat template.** :func:`prompt_completion` renders the prompt messages
with the tokenizer's own chat template and ``add_generation_prompt=True`` — exactly the text the model sees
when it generates — and makes the completion ``answer + eos``. TRL's SFTTrainer masks the prompt tokens of a
prompt/completion dataset (``completion_only_loss``), so the loss covers the answer and the stop token and
nothing else, whether or not the template has ``{% generation %}`` markers and whether or not it closes the
last assistant turn (Qwen1.5-Chat's does not: trained on its rendering, a model never learns to stop).
"""

from __future__ import annotations

import math
import os
from collections import Counter
from pathlib import Path
from typing import Any

from workbench.agent.prompts import layout_of, parse_answer, prompt_messages, render_prompt
from workbench.builders.manifest import verify_built_file
from workbench.errors import ConfigError, LogError
from workbench.fileio import iter_jsonl


def sft_file(dataset_dir: str | os.PathLike, split: str) -> Path:
    """``DIR/{split}.jsonl``; ``DIR`` may also be a memory build folder holding ``sft/``."""
    root = Path(dataset_dir)
    if not (root / f"{split}.jsonl").exists() and (root / "sft" / f"{split}.jsonl").exists():
        root = root / "sft"
    path = root / f"{split}.jsonl"
    if not path.exists():
        raise ConfigError(f"{path}: no SFT split {split!r} here (build one with workbench build memory --fewshot)")
    return path


def _check_row(row: Any, path: Path, lineno: int) -> dict:
    rec = f"line {lineno}"
    if not isinstance(row, dict):
        raise LogError("an SFT row must be a JSON object", file=str(path), record=rec)
    msgs = row.get("messages")
    if not isinstance(msgs, list) or len(msgs) < 2:
        raise LogError("needs a 'messages' list (system?, user, assistant)", file=str(path), record=rec,
                       field="messages")
    for i, m in enumerate(msgs):
        if not isinstance(m, dict) or not isinstance(m.get("content"), str) or m.get("role") not in (
                "system", "user", "assistant"):
            raise LogError("each message needs a role (system|user|assistant) and a string content",
                           file=str(path), record=rec, field=f"messages[{i}]")
    roles = [m["role"] for m in msgs]
    body = roles[1:] if roles[0] == "system" else roles
    if body[-1] != "assistant" or any(r != ("user" if k % 2 == 0 else "assistant") for k, r in enumerate(body)):
        raise LogError(f"roles must be [system,] user, assistant, ... ending with assistant, got {roles}",
                       file=str(path), record=rec, field="messages")
    if "id" not in row:
        raise LogError("missing 'id'", file=str(path), record=rec, field="id")
    return row


def load_sft_rows(dataset_dir: str | os.PathLike, split: str, max_rows: int = 0, *,
                  check_hashes: bool = True) -> list[dict]:
    """The rows of one SFT split (``max_rows`` > 0: the first that many), after checking the file against its
    build's manifest (size always, sha256 with ``check_hashes``): a truncated or edited split is refused."""
    path = sft_file(dataset_dir, split)
    verify_built_file(path, hashes=check_hashes)
    rows = []
    for lineno, row in iter_jsonl(path):
        rows.append(_check_row(row, path, lineno))
        if max_rows and len(rows) >= max_rows:
            break
    if not rows:
        raise ConfigError(f"{path}: no SFT rows")
    return rows


def answer(row: dict) -> str:
    return row["messages"][-1]["content"]


def prompt_completion(rows: list[dict], tokenizer: Any) -> list[dict]:
    """``{"id", "prompt", "completion"}`` per row: the rendered prompt and ``answer + eos``."""
    eos = tokenizer.eos_token
    if not eos:
        raise ConfigError(f"tokenizer {tokenizer.name_or_path!r} has no eos token; the model could not learn to stop")
    return [{"id": str(r["id"]), "prompt": render_prompt(tokenizer, prompt_messages(r)),
             "completion": answer(r) + eos} for r in rows]


def drop_overlong(examples: list[dict], tokenizer: Any, max_length: int | None) -> tuple[list[dict], list[int]]:
    """(examples whose prompt + completion fit ``max_length`` tokens, every example's token count).
    Over-long examples are dropped, never truncated (a cut answer teaches a wrong format)."""
    if not examples:
        return [], []
    lengths = [len(a) + len(b) for a, b in zip(
        tokenizer([e["prompt"] for e in examples], add_special_tokens=False)["input_ids"],
        tokenizer([e["completion"] for e in examples], add_special_tokens=False)["input_ids"], strict=True)]
    if not max_length:
        return examples, lengths
    return [e for e, n in zip(examples, lengths, strict=True) if n <= max_length], lengths


def prompt_version(rows: list[dict]) -> str | None:
    """The one ``prompt_version`` of the rows (None when they carry none); mixed versions are an error."""
    versions = {r.get("prompt_version") for r in rows}
    if len(versions) > 1:
        raise ConfigError(f"SFT rows mix prompt versions {sorted(map(str, versions))}")
    return versions.pop()


def exemplar_counts(rows: list[dict]) -> dict[str, Any]:
    """How many retrieved memories the rows' prompts show: ``{"k": the most, "k_values": every count seen,
    "k_zero_share": the share shown none}`` (what a model trained on them can read)."""
    counts = Counter(len(r.get("exemplar_ids") or []) for r in rows)
    n = sum(counts.values())
    return {"k": max(counts, default=0), "k_values": sorted(counts),
            "k_zero_share": round(counts.get(0, 0) / n, 6) if n else 0.0}


def prompt_layout(rows: list[dict], source: str | os.PathLike) -> str:
    """The prompt layout of the rows' version (the one the agent layer renders for a model trained on them); a version
    the agent layer does not know (older data) is an error naming ``source``."""
    try:
        return layout_of(prompt_version(rows))
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}; rebuild it with workbench build memory") from None


def target_decisions(rows: list[dict], path: str | os.PathLike) -> list[str]:
    """Each row's decision (its answer's ``## Decision``, read with the shared parser) — the target that
    ``eval llm`` scores and ``data.balance`` counts; a row whose answer does not parse is an error naming
    ``path`` and the row."""
    decisions = [parse_answer(answer(r)).decision for r in rows]
    bad = [r["id"] for r, d in zip(rows, decisions, strict=True) if d is None]
    if bad:
        raise LogError("target answer does not parse", file=str(path), record=str(bad[0]), field="messages")
    return decisions  # type: ignore[return-value]


def balance_repeats(items: list[Any], decisions: list[str], max_repeat: int) -> tuple[list[Any], dict[str, int]]:
    """(items with each decision's items repeated, repeats per decision): a decision with n items is repeated
    round(sqrt(n_most / n)) times, at most ``max_repeat`` — square-root class balancing, which lifts the rare
    actions (LCR, STOP are ~3 % of driving) without repeating each of their rows ~16 times, as full balancing
    would. Deterministic: copies follow their original, and the Trainer's sampler shuffles."""
    if max_repeat < 1:
        raise ConfigError(f"data.balance_max_repeat must be >= 1, got {max_repeat}")
    counts = Counter(decisions)
    most = max(counts.values())
    repeats = {d: max(1, min(max_repeat, round(math.sqrt(most / n)))) for d, n in sorted(counts.items())}
    return [x for x, d in zip(items, decisions, strict=True) for _ in range(repeats[d])], repeats
