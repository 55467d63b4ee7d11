"""A verified export bundle, loaded for the closed loop: the encoder (as a :class:`FrameEmbedder`), the memory bank
(base records + tokens, plus the experiences the runner appended durably), the fast LLM's folder.

:func:`load_bundle` runs :func:`workbench.bundle.verify_bundle` first, so a tampered, truncated or
mismatched bundle is refused before any model loads. Appended experiences live in
``BUNDLE/memory/appended.jsonl`` (or ``memory_log``), one JSON line each: ``{"id", "experience", "token",
"written_by"}``; their tokens are checked against the encoder's width when read.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.agent.memory import Experience, MemoryBank
from workbench.agent.memory_config import MemoryConfig
from workbench.bundle import APPENDED, BundleError, verify_bundle
from workbench.config import from_dict, load_yaml
from workbench.models.embed import FrameEmbedder
from workbench.runner.durable import DurableLog


@dataclass
class Bundle:
    root: Path
    manifest: dict
    embedder: object  # workbench.models.embed.FrameEmbedder
    bank: MemoryBank
    log: DurableLog

    @property
    def k(self) -> int:
        return int(self.manifest["retrieval"]["k"])

    @property
    def index(self) -> str:
        return str(self.manifest["retrieval"]["index"])

    @property
    def llm_dir(self) -> Path:
        return self.root / "llm"

    def memory(self, include_appended: bool = True) -> tuple[list[Experience], np.ndarray]:
        """(experiences, tokens [N, D]) of the base bank, then (optionally) every appended experience."""
        exps = list(self.bank.experiences)
        rows = [self.bank.tokens[e.token_index] for e in exps]
        if include_appended:
            for rec in self.log.records:
                exps.append(Experience.from_dict(rec["experience"]))
                rows.append(np.asarray(rec["token"], np.float32))
        tokens = np.stack(rows).astype(np.float32) if rows else np.zeros((0, self.embedder.dim), np.float32)
        return exps, tokens

    def append(self, exp: Experience, token: np.ndarray, written_by: dict | None = None) -> bool:
        """Append one experience durably (fsync); False when its id is already in the log."""
        exp.validate()
        token = np.asarray(token, np.float32).reshape(-1)
        if token.shape[0] != self.embedder.dim:
            raise BundleError(f"part memory: token of {exp.id} has {token.shape[0]} values, encoder {self.embedder.dim}")
        d = exp.to_dict()
        d["token_index"] = None
        return self.log.append({"id": exp.id, "experience": d, "token": [round(float(v), 7) for v in token],
                                "written_by": written_by or {}})

    def memory_config(self):
        """The bank's build config (its description seed and object policy), so live D is rendered as the bank's."""
        p = self.root / "memory" / "config.yaml"
        data = (load_yaml(p).get("memory") if p.exists() else None) or {}
        return from_dict(MemoryConfig, data, str(p))

    def close(self) -> None:
        self.log.close()


def _check_log(log: DurableLog, dim: int) -> None:
    for i, rec in enumerate(log.records, 1):
        tok = rec.get("token")
        if not isinstance(tok, list) or len(tok) != dim or not isinstance(rec.get("experience"), dict):
            raise BundleError(f"part memory: {log.path} record {i} ({rec.get('id')}): needs 'experience' and a "
                              f"{dim}-value 'token' (the encoder's width)")


def load_bundle(path: str | os.PathLike, *, memory_log: str | os.PathLike | None = None,
                check_hashes: bool = True, device: str = "cpu") -> Bundle:
    """Verify and load ``path`` (see the module docstring)."""
    root = Path(path)
    manifest = verify_bundle(root, check_hashes=check_hashes)
    try:
        embedder = FrameEmbedder.from_folder(root / "encoder", device)
    except Exception as e:  # a verified file that still fails to load is a broken export
        raise BundleError(f"part encoder: {root / 'encoder'} does not load: {type(e).__name__}: {e}") from e
    bank = MemoryBank.load(root / "memory")
    if bank.tokens is None or any(e.token_index is None for e in bank.experiences):
        raise BundleError(f"part memory: {root / 'memory'} has records without scene tokens")
    log = DurableLog(memory_log or root / APPENDED, lock=True)  # one drive per memory log
    try:
        _check_log(log, embedder.dim)
    except BundleError:
        log.close()
        raise
    return Bundle(root, manifest, embedder, bank, log)
