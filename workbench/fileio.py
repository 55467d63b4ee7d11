"""Atomic file writes: every output is written under a temporary name beside its target and renamed into
place, so a killed process never leaves a half-written file under a final name.

Temporary names are ``.NAME.tmp-PID-THREAD`` (hidden, unique per process and thread); a builder may sweep
``.*.tmp-*`` left by a killed run.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from workbench.errors import LogError


def temp_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it replaces ``path`` when the block succeeds and is removed
    when it raises. Creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 1) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=indent))


def write_jsonl_atomic(path: str | os.PathLike, rows: Iterable[dict], *, compact: bool = False) -> Path:
    """One JSON object per line (UTF-8, non-ASCII kept); ``compact`` drops the spaces after separators."""
    seps = (",", ":") if compact else None
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        for r in rows:
            fh.write(json.dumps(r, ensure_ascii=False, separators=seps) + "\n")
    return Path(path)


def iter_jsonl(path: str | os.PathLike) -> Iterator[tuple[int, Any]]:
    """``(line number, parsed value)`` of each non-blank line of a JSONL file; a missing file or a malformed
    line raises :class:`~workbench.errors.LogError` naming the file and line (the one reader every JSONL input
    goes through, so every one reports bad input the same way)."""
    p = Path(path)
    try:
        fh = open(p, encoding="utf-8")
    except FileNotFoundError:
        raise LogError(f"missing {p.name}", file=str(p)) from None
    with fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                yield lineno, json.loads(line)
            except json.JSONDecodeError as e:
                raise LogError(f"malformed JSON: {e.msg}", file=str(p), record=f"line {lineno}") from None
