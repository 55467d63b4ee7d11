"""Atomic file writes: every output is written under a temporary name beside its target and renamed into
place, so a killed process never leaves a half-written file under a final name.

Temporary names are ``.NAME.tmp-PID-THREAD`` (hidden, unique per process and thread); a builder may sweep
``.*.tmp-*`` left by a killed run.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from workbench.errors import LogError, WorkbenchError

_TEMP_NAME = re.compile(r"^\..+\.(?:tmp-(\d+)(?:-\d+)?|partial)$")


#: Where a killed run can leave temps under an output it held whole, each listed alone (never walked): the
#: output itself (its final files, ``.EPISODE.partial`` and ``.model.partial`` staging folders), the shard
#: builders' state (``shards``, ``data``, under ``work`` for contrastive and memory builds), a training run's
#: ``checkpoints`` and encoder folders (``best``, ``last``, ``cache``) and a memory build's side outputs.
#: Image folders are left out: a collection's episode holds thousands of images (its folder is staged whole,
#: so no temp is ever inside it), and a build's image temp is a hidden file no manifest or reader takes in.
TEMP_PLACES = ("", "shards", "data", "work", "work/shards", "work/data", "checkpoints", "best", "last", "cache",
               "sft", "leapad", "reflection")


def sweep_stale_temps(folder: str | os.PathLike, places: Iterable[str] = TEMP_PLACES) -> int:
    """Remove the temp files and staging folders (``.NAME.tmp-PID[-THREAD]``, ``.NAME.partial``) a killed run
    left in ``places`` (folders relative to ``folder``; :data:`TEMP_PLACES`); only an exclusive lock holder
    calls it, so no live writer owns them, and a ``tmp-PID`` of a live process is kept anyway. Returns how
    many were removed."""
    root, removed = Path(folder), 0
    for rel in places:
        try:
            entries = list(os.scandir(root / rel))
        except OSError:  # not there (most places are not, in any one output), or unreadable: nothing to sweep
            continue
        for entry in entries:
            m = _TEMP_NAME.match(entry.name)
            if not m or (m.group(1) and _alive(int(m.group(1)))):
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                Path(entry.path).unlink(missing_ok=True)
            removed += 1
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # this process's own leftovers cannot be live: it is only starting
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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


class InUseError(WorkbenchError):
    """Another process holds the output this one would write."""


class OutputLock:
    """An advisory lock (``fcntl.flock``) on an output: a folder or a log file, held until :meth:`release` or
    the process ends (the kernel drops it even on ``kill -9``, so a crashed run never wedges the next one).
    The lock file ``.NAME.lock`` sits beside the output, not inside it, so replacing the output (a rename or an
    overwrite) keeps it; it holds the holder's PID for the error message. ``scope`` names a part of the output
    that may be written alongside others (a cluster task's share: ``task-2-of-8``); ``shared`` locks let such
    parts share the whole output while keeping out a run that wants all of it.
    """

    def __init__(self, target: str | os.PathLike, scope: str = "", *, shared: bool = False):
        self.target = Path(target)
        suffix = f".{scope}" if scope else ""
        self.path = self.target.with_name(f".{self.target.name}{suffix}.lock")
        self.shared = shared
        self.whole = not scope and not shared  # the sole writer of all of the output
        self._fd: int | None = None

    def acquire(self) -> OutputLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode("ascii", "replace").split() or ["?"]
            os.close(fd)
            raise InUseError(f"{self.target} is in use by PID {', '.join(holder)} (another run writes it); wait "
                             f"for that run to end or choose another output") from None
        if not self.shared:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            if self.whole:  # the sole writer now: what a killed run left is garbage (not so for a task's share)
                sweep_stale_temps(self.target)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


@contextlib.contextmanager
def output_lock(out: str | os.PathLike, num_tasks: int = 1, task_index: int = 0,
                finalize: bool = False) -> Iterator[None]:
    """Hold an output folder for this process (:class:`OutputLock`): a one-machine run holds it alone; the
    tasks of a job array (``num_tasks`` > 1, or the merge step ``finalize``) share it, each holding its own
    share, so two runs never write one folder at once."""
    with contextlib.ExitStack() as stack:
        if num_tasks == 1 and not finalize:
            stack.enter_context(OutputLock(out))
        else:
            stack.enter_context(OutputLock(out, shared=True))
            stack.enter_context(OutputLock(out, "finalize" if finalize else f"task-{task_index}-of-{num_tasks}"))
        yield


def staged_dir(final: str | os.PathLike) -> Path:
    """An empty folder beside ``final`` to write a folder (a model) into before :func:`publish_dir` renames it
    into place, so a save killed halfway never leaves a half folder under ``final``."""
    final = Path(final)
    tmp = final.with_name(f".{final.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def publish_dir(tmp: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Rename the finished staging folder ``tmp`` to ``final`` (replacing an older one)."""
    final = Path(final)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final
