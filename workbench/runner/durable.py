"""An append-only JSONL log that survives ``kill -9``: the bank's appended experiences and the drive's
finished episodes.

Each record is one line written with a single ``write`` on an ``O_APPEND`` descriptor and ``fsync``-ed
before :meth:`DurableLog.append` returns, so a record the caller was told about is on disk. A process killed
mid-write can leave at most one partial last line (no newline); readers skip it and the next writer cuts
it off before appending (so it never glues onto a new record). Records carry a key (``key_field``);
appending a key already in the log is a no-op, so a restarted run that redoes an unfinished episode never
duplicates what that episode had already written.

One writer at a time: a writer holds an exclusive lock on the log (:class:`~workbench.fileio.OutputLock`)
from its first append (or from opening, with ``lock=True``, so a second run fails before doing any work) until
:meth:`DurableLog.close`; under the lock it re-reads the log, so nothing another run wrote is lost or cut.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from workbench.errors import LogError
from workbench.fileio import OutputLock


class DurableLog:
    def __init__(self, path: str | os.PathLike, key_field: str = "id", *, lock: bool = False):
        self.path = Path(path)
        self.key_field = key_field
        self.records: list[dict] = []
        self.keys: set[str] = set()
        self._fd: int | None = None
        self._valid_bytes = 0
        self._lock = OutputLock(self.path)
        if lock:
            self._lock.acquire()
        self._read()

    def _read(self) -> None:
        self.records, self.keys, self._valid_bytes = [], set(), 0
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1  # a partial last line (killed mid-write) is not a record
        for lineno, line in enumerate(data[:end].splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                key = str(rec[self.key_field])
            except (ValueError, KeyError, TypeError) as e:
                raise LogError(f"unreadable record: {e}", file=str(self.path), record=f"line {lineno}") from None
            if key not in self.keys:
                self.keys.add(key)
                self.records.append(rec)
        self._valid_bytes = end

    def _open(self) -> int:
        if self._fd is None:
            if self._lock._fd is None:  # a reader turning writer: lock, then see what others wrote meanwhile
                self._lock.acquire()
                self._read()
            self.path.parent.mkdir(parents=True, exist_ok=True)
            created = not self.path.exists()
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            if created:  # the new directory entry must survive a crash too
                dfd = os.open(self.path.parent, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
            if os.fstat(fd).st_size > self._valid_bytes:
                os.ftruncate(fd, self._valid_bytes)  # drop the partial line a killed writer left
                os.fsync(fd)
            self._fd = fd
        return self._fd

    def append(self, record: dict[str, Any]) -> bool:
        """Write ``record`` durably; False (nothing written) when its key is already in the log."""
        key = str(record[self.key_field])
        if key in self.keys:
            return False
        line = (json.dumps(record, ensure_ascii=False, separators=(",", ":")) + "\n").encode("utf-8")
        fd = self._open()
        written = os.write(fd, line)
        if written != len(line):
            raise OSError(f"{self.path}: short write ({written} of {len(line)} bytes)")
        os.fsync(fd)
        self._valid_bytes += written
        self.keys.add(key)
        self.records.append(record)
        return True

    def __len__(self) -> int:
        return len(self.records)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self._lock.release()

    def __enter__(self) -> DurableLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
