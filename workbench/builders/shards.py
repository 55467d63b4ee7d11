"""A small generic sharded, parallel, resumable, atomic writer for builders, across processes and machines.

A builder turns its input into :class:`WorkItem` s (a stable ``item_id``, a ``split`` and a picklable
``payload``), and gives a top-level (picklable) ``process(payload) -> ItemOutput`` that returns the rows of
that item (JSON-serialisable dicts) and integer counters. Then

* :func:`plan_shards` groups the items of each split, in the given order, into shards of ``shard_size`` items
  (so the shard an item lands in depends only on the item list, never on timing, workers or tasks);
* :func:`process_shards` builds the shards one task owns (:class:`Tasks`: shard ``k`` of the plan belongs to
  task ``k % num_tasks``; one task by default) in parallel (``workers`` processes; ``workers=1`` runs
  in-process), each written atomically as ``shards/{split}-{i:05d}.jsonl`` and, when a ``schema`` is given,
  ``data/{split}-{i:05d}.parquet``; a ``shards/{split}-{i:05d}.done`` JSON marker (fingerprint, item ids
  digest, row count, counters, bad items) is written **last**. A restart with the same arguments skips shards
  whose marker matches, so a killed build ends with the same bytes as an uninterrupted one. A marker with
  another fingerprint (different config or input) is an error: a finished artifact is never overwritten
  silently (pass ``overwrite=True`` to rebuild, on one task);
* :func:`run_shards` (what builders call) processes this task's shards and, once every shard of the plan
  has its marker, merges them: the shards of each split concatenated into ``{split}.jsonl`` and the shard
  index ``shards/index.json``; the builder then writes its own outputs and manifest. Who merges: a
  one-task build; an explicit finalize (``Tasks(finalize_only=True)``, ``--finalize``); or, in a job
  array, the task that finds every shard done and wins the exclusive claim ``shards/finalize.claim`` (so
  two tasks finishing together never both merge). The others return their status (``complete: False``).
  Tasks on several machines need the output folder on a shared file system.

Bad records: ``process`` raises :class:`~workbench.errors.LogError` (or ``OSError`` / ``ValueError`` for
an unreadable image) naming its source; without ``skip_bad`` the build stops with that error and the
item id; with ``skip_bad`` the item is counted in ``bad`` (with its message) and the build goes on.

Everything written is deterministic given the items and ``process`` (no timestamps, no timings, nothing that
depends on the number of workers or tasks), so a 3-task build gives the bytes of a 1-task build.
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import json
import logging
import multiprocessing as mp
import os
import shutil
import signal
import socket
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.builders.shard_markers import (
    DATA_DIR,
    SHARDS_DIR,
    file_sha256,
    intact,
    load_markers,
    read_marker,
    sweep_temp,
)
from workbench.errors import ConfigError, LogError
from workbench.fileio import atomic_path, write_bytes_atomic

log = logging.getLogger(__name__)

#: OS errors of the output side (disk full, quota, read-only or forbidden folder): never a bad input record.
_DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES)
SHARD_INDEX = "index.json"  # under shards/: the merged shard list (the builder's manifest.json is the dataset's)
FINALIZE_CLAIM = "finalize.claim"  # under shards/: created by the one task of an array that merges the shards


@dataclass
class WorkItem:
    item_id: str  # stable and unique (e.g. "scene-0061/000012")
    split: str  # train | val | ...
    payload: Any  # picklable input of ``process``


@dataclass
class ItemOutput:
    rows: list[dict] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)


@dataclass
class Shard:
    split: str
    index: int
    items: list[WorkItem]

    @property
    def name(self) -> str:
        return f"{self.split}-{self.index:05d}"

    def digest(self) -> str:
        return hashlib.sha256("\n".join(i.item_id for i in self.items).encode()).hexdigest()[:16]


def plan_shards(items: Sequence[WorkItem], shard_size: int) -> list[Shard]:
    """Shards per split in first-appearance order of splits; items keep their order."""
    if shard_size < 1:
        raise ConfigError(f"shard_size must be >= 1, got {shard_size}")
    seen: set[str] = set()
    by_split: dict[str, list[WorkItem]] = {}
    for it in items:
        if it.item_id in seen:
            raise ConfigError(f"duplicate work item id {it.item_id!r}")
        seen.add(it.item_id)
        by_split.setdefault(it.split, []).append(it)
    shards = []
    for split, its in by_split.items():
        for k in range(0, len(its), shard_size):
            shards.append(Shard(split, k // shard_size, its[k:k + shard_size]))
    return shards


def _jsonl(rows: list[dict]) -> bytes:
    return "".join(json.dumps(r, ensure_ascii=False, separators=(",", ":")) + "\n" for r in rows).encode()


def _write_parquet(path: Path, rows: list[dict], schema: Any) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(rows, schema=schema)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def _run_one(shard: Shard, process: Callable[[Any], ItemOutput], out_dir: str, fingerprint: str,
             schema: Any, skip_bad: bool) -> dict:
    """Process and write one shard; returns its marker dict, or ``{"error": …}`` for a bad item."""
    out = Path(out_dir)
    rows: list[dict] = []
    counters: dict[str, int] = {}
    bad: list[dict] = []
    for it in shard.items:
        try:
            res = process(it.payload)
        except OSError as e:
            if e.errno in _DISK_ERRNOS:  # the output side failed, not this record: stop the build
                raise
            info = {"item": it.item_id, "error": f"{type(e).__name__}: {e}"}
            if not skip_bad:
                return {"error": info}
            bad.append(info)
            continue
        except (LogError, ValueError) as e:
            info = {"item": it.item_id, "error": f"{type(e).__name__}: {e}"}
            if not skip_bad:
                return {"error": info}
            bad.append(info)
            continue
        rows.extend(res.rows)
        for k, v in res.counters.items():
            counters[k] = counters.get(k, 0) + int(v)
    data = _jsonl(rows)
    write_bytes_atomic(out / SHARDS_DIR / f"{shard.name}.jsonl", data)
    sha = {f"{SHARDS_DIR}/{shard.name}.jsonl": hashlib.sha256(data).hexdigest()}
    if schema is not None and rows:
        _write_parquet(out / DATA_DIR / f"{shard.name}.parquet", rows, schema)
        sha[f"{DATA_DIR}/{shard.name}.parquet"] = file_sha256(out / DATA_DIR / f"{shard.name}.parquet")
    marker = {"fingerprint": fingerprint, "shard": shard.name, "items": len(shard.items), "items_digest": shard.digest(),
              "rows": len(rows), "counters": dict(sorted(counters.items())), "bad": bad, "sha256": sha}
    write_bytes_atomic(out / SHARDS_DIR / f"{shard.name}.done", json.dumps(marker, indent=1).encode())
    return marker


def _worker_init() -> None:
    """Worker processes die with the parent (Linux), so a killed build leaves no orphans writing shards."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


# ------------------------------------------------------------------------------------------------ tasks

@dataclass(frozen=True)
class Tasks:
    """Which shards this process builds: shard ``k`` of the plan belongs to task ``k % num_tasks``.

    ``finalize_only``: build nothing, merge the shards every task has written (an error names the missing
    ones). A single task (the default) builds everything and merges.
    """

    num_tasks: int = 1
    task_index: int = 0
    finalize_only: bool = False

    def __post_init__(self) -> None:
        if self.num_tasks < 1:
            raise ConfigError(f"--num-tasks must be >= 1, got {self.num_tasks}")
        if not 0 <= self.task_index < self.num_tasks:
            raise ConfigError(f"--task-index must be in [0, {self.num_tasks}), got {self.task_index}")

    @classmethod
    def resolve(cls, num_tasks: int | None = None, task_index: int | None = None, finalize: bool = False,
                env: Mapping[str, str] | None = None) -> Tasks:
        """From explicit values, else a Slurm job array's ``SLURM_ARRAY_TASK_COUNT`` / ``SLURM_ARRAY_TASK_ID``
        (minus ``SLURM_ARRAY_TASK_MIN``, so ``--array=1-3`` works too), else one task."""
        env = os.environ if env is None else env
        if finalize:
            return cls(1, 0, finalize_only=True)

        def _env_int(name: str) -> int | None:
            raw = env.get(name)
            if raw in (None, ""):
                return None
            try:
                return int(raw)
            except ValueError:
                raise ConfigError(f"environment variable {name}={raw!r} is not an integer") from None

        if num_tasks is None:
            num_tasks = _env_int("SLURM_ARRAY_TASK_COUNT")
        if task_index is None:
            tid = _env_int("SLURM_ARRAY_TASK_ID")
            task_index = None if tid is None else tid - (_env_int("SLURM_ARRAY_TASK_MIN") or 0)
        if num_tasks is None and task_index is not None:
            raise ConfigError("--task-index needs --num-tasks (or SLURM_ARRAY_TASK_COUNT)")
        return cls(num_tasks or 1, task_index or 0)

    @property
    def single(self) -> bool:
        return self.num_tasks == 1 and not self.finalize_only

    def owns(self, position: int) -> bool:
        return not self.finalize_only and position % self.num_tasks == self.task_index

    def check_overwrite(self, overwrite: bool) -> None:
        """overwrite clears the folder at start, which would delete other tasks' shards."""
        if overwrite and not self.single:
            raise ConfigError("overwrite=true with several tasks (or --finalize) would delete other tasks' "
                              "shards; clear the output folder first, or rebuild on one task")


@dataclass
class ShardState:
    """The plan and the markers found or written by :func:`process_shards`."""

    out: Path
    shards: list[Shard]
    markers: dict[str, dict]
    fingerprint: str
    num_items: int
    shard_size: int
    tasks: Tasks
    built: int = 0  # shards built by this call

    @property
    def missing(self) -> list[str]:
        return [sh.name for sh in self.shards if sh.name not in self.markers]

    @property
    def complete(self) -> bool:
        return not self.missing

    def status(self, note: str = "") -> dict:
        """What a task reports when it does not merge (others are still running, or one of them merges)."""
        missing = self.missing
        return {"complete": False, "num_tasks": self.tasks.num_tasks, "task_index": self.tasks.task_index,
                "shards_built": self.built, "shards_done": len(self.shards) - len(missing),
                "shards_total": len(self.shards), "missing_shards": missing[:20], "note": note}


def _raise_bad(res: dict) -> None:
    info = res["error"]
    raise LogError(f"bad record (item {info['item']}): {info['error']} — fix the input (`workbench inspect "
                   "--check` lists every problem), or count and skip such records: build instruct --skip-bad, build "
                   "memory skip_bad=true", record=info["item"])


def process_shards(out_dir: str | Path, items: Sequence[WorkItem], process: Callable[[Any], ItemOutput], *,
                   fingerprint: str, shard_size: int = 500, workers: int = 1, skip_bad: bool = False,
                   schema: Any = None, overwrite: bool = False, progress: bool = True, desc: str = "shards",
                   tasks: Tasks | None = None) -> ShardState:
    """Build the unfinished shards this task owns (see the module docstring); returns the plan and markers.

    ``fingerprint``: a string that changes whenever the config or input changes (e.g. a hash of the
    resolved config). ``schema``: a ``pyarrow.Schema`` for the Parquet copy (None: JSONL only). Raises
    :class:`LogError` for a bad item (without ``skip_bad``) and :class:`ConfigError` when ``out_dir`` holds
    shards built with another fingerprint.
    """
    from tqdm import tqdm

    tasks = tasks or Tasks()
    tasks.check_overwrite(overwrite)
    out = Path(out_dir)
    items = list(items)
    shards = plan_shards(items, shard_size)
    (out / SHARDS_DIR).mkdir(parents=True, exist_ok=True)
    if schema is not None:
        (out / DATA_DIR).mkdir(parents=True, exist_ok=True)
        # Import Parquet support (it pulls in pandas, ~0.5 s) once here, so forked workers inherit it.
        import pyarrow as pa
        import pyarrow.parquet  # noqa: F401

        pa.Table.from_pylist([], schema=schema)
    if tasks.single:  # with several tasks another one may be writing right now
        sweep_temp(out)
    markers = load_markers(out, shards, fingerprint, overwrite)
    if overwrite:
        (out / SHARDS_DIR / SHARD_INDEX).unlink(missing_ok=True)
    todo = [sh for k, sh in enumerate(shards) if tasks.owns(k) and sh.name not in markers]
    state = ShardState(out, shards, markers, fingerprint, len(items), shard_size, tasks)
    mine = sum(1 for k in range(len(shards)) if tasks.owns(k))
    bar = tqdm(total=mine, initial=mine - len(todo), desc=desc, unit="shard", disable=not progress or not mine)

    def _accept(res: dict) -> None:
        if "error" in res:
            _raise_bad(res)
        markers[res["shard"]] = res
        state.built += 1
        bar.update(1)

    try:
        if workers <= 1 or len(todo) <= 1:
            for sh in todo:
                _accept(_run_one(sh, process, str(out), fingerprint, schema, skip_bad))
        else:
            ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
                futs = [pool.submit(_run_one, sh, process, str(out), fingerprint, schema, skip_bad) for sh in todo]
                try:
                    for f in as_completed(futs):
                        _accept(f.result())
                except BaseException:
                    for f in futs:
                        f.cancel()
                    raise
    finally:
        bar.close()
    # Other tasks' shards finished meanwhile count too: the last task to finish sees them all.
    for sh in shards:
        if sh.name not in markers:
            m = read_marker(out, sh)
            if (m is not None and m.get("fingerprint") == fingerprint and m.get("items_digest") == sh.digest()
                    and intact(out, m)):
                markers[sh.name] = m
    return state


def merge_shards(state: ShardState) -> dict:
    """Concatenate the shards of each split (plan order) into ``{split}.jsonl``, write ``shards/index.json``;
    returns ``{"fingerprint", "num_items", "shard_size", "splits": {split: rows}, "counters", "bad",
    "shards"}``. Every shard must be finished."""
    if not state.complete:
        missing = state.missing
        raise ConfigError(f"{state.out}: cannot merge, {len(missing)} of {len(state.shards)} shards are not built "
                          f"yet ({', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}); run the "
                          "missing tasks (same arguments) first")
    out, shards = state.out, state.shards
    for split in dict.fromkeys(sh.split for sh in shards):
        with atomic_path(out / f"{split}.jsonl") as tmp, open(tmp, "wb") as fh:
            for sh in (s for s in shards if s.split == split):
                with open(out / SHARDS_DIR / f"{sh.name}.jsonl", "rb") as src:
                    shutil.copyfileobj(src, fh)
    splits: dict[str, int] = {}
    counters: dict[str, int] = {}
    bad: list[dict] = []
    ordered = [state.markers[sh.name] for sh in shards]
    for m in ordered:
        split = m["shard"].rsplit("-", 1)[0]
        splits[split] = splits.get(split, 0) + m["rows"]
        for k, v in m["counters"].items():
            counters[k] = counters.get(k, 0) + v
        bad.extend(m["bad"])
    index = {"complete": True, "fingerprint": state.fingerprint, "num_items": state.num_items, "shard_size": state.shard_size,
             "splits": splits, "counters": dict(sorted(counters.items())), "bad": bad,
             "shards": [{k: m[k] for k in ("shard", "items", "rows", "items_digest")} for m in ordered]}
    write_bytes_atomic(out / SHARDS_DIR / SHARD_INDEX, json.dumps(index, indent=1).encode())
    return index


def claim_finalize(out_dir: str | Path) -> bool:
    """True for the one process that creates ``shards/finalize.claim`` (exclusive create, also on NFS): it
    merges. The claim stays (build state), so a rerun of the array never merges twice; a merge that died is
    redone by ``--finalize`` or a one-task run, which merge without claiming."""
    path = Path(out_dir) / SHARDS_DIR / FINALIZE_CLAIM
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as fh:
        fh.write(f"{socket.gethostname()}:{os.getpid()}\n")
    return True


def run_shards(out_dir: str | Path, items: Sequence[WorkItem], process: Callable[[Any], ItemOutput], *,
               tasks: Tasks | None = None, **kw: Any) -> dict:
    """Build this task's shards (:func:`process_shards`, same keywords) and merge every shard when this
    process is the one to (one task; ``finalize_only``; or the task that finds all shards done and claims
    the merge). Returns :func:`merge_shards`' index (``complete: True``), else the task's status
    (``complete: False``): the caller then writes nothing else."""
    tasks = tasks or Tasks()
    state = process_shards(out_dir, items, process, tasks=tasks, **kw)
    if tasks.single or tasks.finalize_only:
        return merge_shards(state)  # raises, naming missing shards, when a finalize comes too early
    if not state.complete:
        return state.status("other tasks still have shards to build; the last one to finish merges them")
    if not claim_finalize(out_dir):
        return state.status("another task claimed the merge (if it died, run the build again with --finalize)")
    return merge_shards(state)
