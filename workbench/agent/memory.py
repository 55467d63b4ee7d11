"""The experience record and the memory bank on disk.

A bank is a folder: ``bank.jsonl`` (one :class:`Experience` per line), ``tokens.npy`` (float32 [N, D], row
``token_index`` of each experience, optional), ``stats.json`` (counts and the ``prompt_version`` the bank's
texts were made for) and ``config.yaml``. Load it as a :class:`MemoryBank` (records + tokens), as a list of
records (:func:`load_experiences`) or as a ``datasets.Dataset`` (:meth:`MemoryBank.to_hf_dataset`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from workbench.agent.prompts import PROMPT_VERSION, answer_text
from workbench.agent.vocabulary import META_ACTIONS
from workbench.config import save_config
from workbench.errors import ConfigError, LogError
from workbench.fileio import atomic_path, iter_jsonl, write_json_atomic, write_jsonl_atomic

BANK_FILE = "bank.jsonl"
TOKENS_FILE = "tokens.npy"
STATS_FILE = "stats.json"
CONFIG_FILE = "config.yaml"
OUTCOMES = ("ok", "accident")
#: Where an experience's R/S came from.
ORIGINS = ("expert", "analytic", "llm", "import", "reflection")


@dataclass
class SourceRef:
    """The log frame an experience was made from."""

    source: str
    episode_id: str
    frame_index: int
    timestamp_us: int


@dataclass
class Experience:
    id: str
    source_ref: SourceRef | None
    description: str  # D: the scene summary (VLM output, or rendered from ground-truth objects)
    ego_text: str  # "Your current speed is X m/s ..., navigation: ..."
    reasoning: str  # R
    decision: str | None  # S, one of META_ACTIONS; None only when a teacher failed
    outcome: str = "ok"  # one of OUTCOMES
    origin: str = "analytic"  # one of ORIGINS
    split: str = "train"
    ego_state: list[float] = field(default_factory=list)  # the 9-value ego_state_vector
    token_index: int | None = None  # row in tokens.npy
    teacher: dict[str, Any] = field(default_factory=dict)  # e.g. {"name": "llm", "failed": true, "raw": "..."}
    extras: dict[str, Any] = field(default_factory=dict)
    expert_action: str | None = None  # the expert's own meta-action (simulator expert, trajectory label), when known

    def validate(self) -> None:
        if self.decision is not None and self.decision not in META_ACTIONS:
            raise LogError(f"decision {self.decision!r} is not one of {META_ACTIONS}", record=self.id, field="decision")
        if self.outcome not in OUTCOMES:
            raise LogError(f"outcome {self.outcome!r} is not one of {OUTCOMES}", record=self.id, field="outcome")
        if self.origin not in ORIGINS:
            raise LogError(f"origin {self.origin!r} is not one of {ORIGINS}", record=self.id, field="origin")
        if self.expert_action is not None and self.expert_action not in META_ACTIONS:
            raise LogError(f"expert_action {self.expert_action!r} is not one of {META_ACTIONS}", record=self.id,
                           field="expert_action")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Experience:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise LogError(f"unknown key(s) {unknown} in experience", record=d.get("id"), field=unknown[0])
        d = dict(d)
        if d.get("source_ref") is not None:
            d["source_ref"] = SourceRef(**d["source_ref"])
        exp = cls(**d)
        exp.validate()
        return exp

    def answer_text(self) -> str:
        """The assistant turn used for SFT and by LeapAD: ``## Reasoning\\n…\\n## Decision\\n<ACTION>``."""
        return answer_text(self.reasoning, self.decision)


def usable(e: Experience, include_accidents: bool = False) -> bool:
    """Whether an experience can be shown or trained on: it has a decision, its teacher did not fail, and it
    ended well unless accidents are asked for."""
    return e.decision is not None and not e.teacher.get("failed") and (include_accidents or e.outcome == "ok")


def experience_dict(e: Experience) -> dict:
    """Equal to ``e.to_dict()`` but without ``dataclasses.asdict``'s deep copies (the bank serialises 20k of
    these); nested values of ``teacher``/``extras`` are shared, so serialise the result, do not mutate it."""
    ref = e.source_ref
    return {"id": e.id, "source_ref": None if ref is None else {"source": ref.source, "episode_id": ref.episode_id,
                                                                 "frame_index": ref.frame_index,
                                                                 "timestamp_us": ref.timestamp_us},
            "description": e.description, "ego_text": e.ego_text, "reasoning": e.reasoning, "decision": e.decision,
            "outcome": e.outcome, "origin": e.origin, "split": e.split, "ego_state": list(e.ego_state),
            "token_index": e.token_index, "teacher": dict(e.teacher), "extras": dict(e.extras),
            "expert_action": e.expert_action}


def load_experiences(path: str | os.PathLike) -> list[Experience]:
    """The records of a bank folder (or a ``bank.jsonl`` file), strictly; errors name file and line."""
    path = Path(path)
    bank_file = path / BANK_FILE if path.is_dir() else path
    if not bank_file.exists():
        raise LogError("no memory bank here", file=str(bank_file))
    exps = []
    for lineno, d in iter_jsonl(bank_file):
        try:
            exps.append(Experience.from_dict(d))
        except LogError as e:
            raise LogError(e.reason, file=str(bank_file), record=f"line {lineno}", field=e.field) from None
        except TypeError as e:
            raise LogError(f"bad experience: {e}", file=str(bank_file), record=f"line {lineno}") from None
    return exps


class MemoryBank:
    """Experiences plus optional scene tokens; a folder on disk (``bank.jsonl`` + ``tokens.npy`` + ...)."""

    def __init__(self, experiences: list[Experience], tokens: np.ndarray | None = None,
                 stats: dict | None = None):
        self.experiences = list(experiences)
        self.tokens = None if tokens is None else np.asarray(tokens, dtype=np.float32)
        self.stats = stats or {}
        self._check_tokens()

    def _check_tokens(self) -> None:
        if self.tokens is None:
            return
        if self.tokens.ndim != 2:
            raise LogError(f"tokens must be [N, D], got shape {self.tokens.shape}", file=TOKENS_FILE)
        for e in self.experiences:
            if e.token_index is not None and not 0 <= e.token_index < len(self.tokens):
                raise LogError(f"token_index {e.token_index} outside tokens.npy ({len(self.tokens)} rows)",
                               file=TOKENS_FILE, record=e.id, field="token_index")

    def __len__(self) -> int:
        return len(self.experiences)

    def __iter__(self) -> Iterator[Experience]:
        return iter(self.experiences)

    def __getitem__(self, i: int) -> Experience:
        return self.experiences[i]

    def split(self, name: str) -> list[Experience]:
        return [e for e in self.experiences if e.split == name]

    def attach_tokens(self, tokens: np.ndarray, ids: list[str] | None = None) -> None:
        """Scene tokens [N, D] from an encoder: row i belongs to ``ids[i]`` (default: the bank order)."""
        tokens = np.asarray(tokens, dtype=np.float32)
        ids = ids if ids is not None else [e.id for e in self.experiences]
        if len(ids) != len(tokens):
            raise ConfigError(f"{len(tokens)} token rows for {len(ids)} ids")
        row = {i: k for k, i in enumerate(ids)}
        for e in self.experiences:
            e.token_index = row.get(e.id)
        self.tokens = tokens
        self._check_tokens()

    def compute_stats(self) -> dict:
        exps = self.experiences
        return {
            "records": len(exps),
            "splits": dict(sorted(Counter(e.split for e in exps).items())),
            "decisions": dict(sorted(Counter(str(e.decision) for e in exps).items())),
            "origins": dict(sorted(Counter(e.origin for e in exps).items())),
            "outcomes": dict(sorted(Counter(e.outcome for e in exps).items())),
            "teacher_failed": sum(1 for e in exps if e.teacher.get("failed")),
            "episodes": len({(e.source_ref.source, e.source_ref.episode_id) for e in exps if e.source_ref}),
            "with_token": sum(1 for e in exps if e.token_index is not None),
        }

    # -- disk ----------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike) -> MemoryBank:
        """Load a bank folder (or a ``bank.jsonl`` file) strictly; errors name file and line."""
        path = Path(path)
        folder = path if path.is_dir() else path.parent
        exps = load_experiences(path)
        tokens = np.load(folder / TOKENS_FILE) if (folder / TOKENS_FILE).exists() else None
        stats = json.loads((folder / STATS_FILE).read_text()) if (folder / STATS_FILE).exists() else {}
        try:
            return cls(exps, tokens, stats)
        except LogError as e:
            raise LogError(e.reason, file=str(folder / TOKENS_FILE), record=e.record, field=e.field) from None

    def save(self, path: str | os.PathLike, *, overwrite: bool = False, config: Any = None,
             tokens_dtype: str = "float32") -> Path:
        """Write ``bank.jsonl`` (+ ``tokens.npy``, ``stats.json``, ``config.yaml``) atomically per file.

        ``stats.json`` is written last (its presence marks a finished bank) and records ``prompt_version``.
        ``tokens_dtype="float16"`` stores the tokens in half precision (a small bundle; read back as float32)."""
        folder = Path(path)
        if (folder / BANK_FILE).exists() and not overwrite:
            raise ConfigError(f"{folder / BANK_FILE} already exists; pass overwrite=true to replace it")
        folder.mkdir(parents=True, exist_ok=True)
        ids = [e.id for e in self.experiences]
        dup = [i for i, n in Counter(ids).items() if n > 1]
        if dup:
            raise LogError(f"duplicate experience id(s) {dup[:5]}", record=dup[0], field="id")
        for e in self.experiences:
            e.validate()
        if self.tokens is not None:
            with atomic_path(folder / TOKENS_FILE) as tmp, open(tmp, "wb") as fh:  # a path would get ".npy" appended
                np.save(fh, self.tokens.astype(tokens_dtype))
        elif (folder / TOKENS_FILE).exists():
            (folder / TOKENS_FILE).unlink()  # stale tokens of a previous bank would misalign
        write_jsonl_atomic(folder / BANK_FILE, (experience_dict(e) for e in self.experiences), compact=True)
        if config is not None:
            save_config(config, folder / CONFIG_FILE)
        self.stats = {**self.stats, **self.compute_stats(), "prompt_version": PROMPT_VERSION}
        write_json_atomic(folder / STATS_FILE, self.stats)
        return folder

    def to_hf_dataset(self):
        """The bank as an in-memory ``datasets.Dataset``; ``teacher``/``extras`` as JSON strings, ``token`` a
        float list (empty when the experience has none)."""
        import datasets  # heavy; only this method needs it

        rows = []
        for e in self.experiences:
            d = e.to_dict()
            d["teacher"] = json.dumps(d["teacher"], sort_keys=True)
            d["extras"] = json.dumps(d["extras"], sort_keys=True)
            d["source_ref"] = d["source_ref"] or {"source": "", "episode_id": "", "frame_index": -1, "timestamp_us": -1}
            d["token"] = [] if self.tokens is None or e.token_index is None else self.tokens[e.token_index].tolist()
            d["token_index"] = -1 if e.token_index is None else e.token_index
            rows.append(d)
        return datasets.Dataset.from_list(rows)
