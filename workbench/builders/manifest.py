"""``manifest.json``: what makes a built dataset folder self-describing and checkable.

Every builder (instruct, contrastive, memory) writes ``manifest.json`` as the **last** file of a build, so its
presence marks a finished folder. It holds (see ``docs/formats.md``)::

    format, format_version      "leapvad-workbench-dataset", 1
    builder                     instruct | contrastive | memory
    workbench_version           workbench.__version__ of the build
    prompt_version              the prompt template version the rows were rendered with (PROMPT_VERSION)
    config                      the builder's resolved config (the same as config.yaml)
    sources                     the input dataset specs (name, source, input, cameras, options, split)
    counts                      rows per split of the main table
    splits                      split -> the file holding it (relative)
    info                        builder-specific facts (e.g. contrastive: images copy|reference, image_roots)
    files                       every file of the folder (relative POSIX path -> sha256, bytes), except the
                                manifest itself, timings.json (wall-clock times), the build state (shards/, work/) a finished build no
                                longer needs and preview/

Nothing in it depends on time, host, workers or tasks, so the manifest of a 3-task build equals a 1-task
build's. Paths inside the folder are relative, so the folder can be moved or copied anywhere.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from workbench import __version__
from workbench.agent.prompts import PROMPT_VERSION  # the agent layer owns the prompt template's version
from workbench.config import to_dict
from workbench.errors import LogError
from workbench.fileio import write_bytes_atomic

MANIFEST_FILE = "manifest.json"
FORMAT = "leapvad-workbench-dataset"
FORMAT_VERSION = 1
BUILDERS = ("instruct", "contrastive", "memory")
#: Not part of the dataset, so not in ``files``: build state (resumption data, may be deleted) and the
#: HTML preview ``workbench preview`` may add later.
BUILD_STATE_DIRS = ("shards", "work", "preview")
REQUIRED_KEYS = ("format", "format_version", "builder", "workbench_version", "prompt_version", "config",
                 "sources", "counts", "splits", "files")



def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_table(root: str | os.PathLike) -> dict[str, dict]:
    """``{relative POSIX path: {"sha256", "bytes"}}`` of every file under ``root`` (sorted), without the
    manifest, hidden temp files and the build-state folders."""
    root = Path(root)
    out: dict[str, dict] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        rel_dir = Path(dirpath).relative_to(root)
        if rel_dir == Path("."):
            dirnames[:] = [d for d in dirnames if d not in BUILD_STATE_DIRS]
        dirnames.sort()
        for name in sorted(filenames):
            if name.startswith(".") or (rel_dir == Path(".") and name in (MANIFEST_FILE, TIMINGS_FILE)):
                continue
            p = Path(dirpath) / name
            out[(rel_dir / name).as_posix()] = {"sha256": _sha256(p), "bytes": p.stat().st_size}
    return dict(sorted(out.items()))


def spec_record(spec: Any) -> dict:
    """A dataset spec as the manifest keeps it (``spec_path`` says where the YAML was, for provenance)."""
    return to_dict(spec)


def write_manifest(out_dir: str | os.PathLike, *, builder: str, config: Any, specs: list[Any],
                   counts: dict[str, int], splits: dict[str, str], info: dict | None = None) -> dict:
    """Hash every file of ``out_dir`` and write ``manifest.json`` (atomically, last); returns it."""
    if builder not in BUILDERS:
        raise ValueError(f"builder {builder!r} is not one of {BUILDERS}")

    out = Path(out_dir)
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "builder": builder,
        "workbench_version": __version__, "prompt_version": PROMPT_VERSION,
        "config": to_dict(config), "sources": [spec_record(s) for s in specs],
        "counts": dict(counts), "splits": dict(splits), "info": info or {}, "files": file_table(out),
    }
    write_bytes_atomic(out / MANIFEST_FILE, json.dumps(manifest, indent=1, ensure_ascii=False).encode())
    return manifest


def read_manifest(path: str | os.PathLike) -> dict:
    """The manifest of a dataset folder; :class:`LogError` naming what is missing when it is not one."""
    root = Path(path)
    if not root.exists():
        raise LogError("no such dataset folder", file=str(root))
    if not root.is_dir():
        raise LogError("not a dataset folder (a built dataset is a folder with manifest.json)", file=str(root))
    mf = root / MANIFEST_FILE
    if not mf.exists():
        if (root / "shards").is_dir() or (root / "work" / "shards").is_dir():
            why = ("an unfinished build: shards are here but no manifest.json; run the missing tasks, or "
                   "`workbench build ... --finalize` with the same arguments")
        else:
            have = sorted(p.name for p in root.iterdir())[:12]
            why = f"not a built dataset: manifest.json is missing (the folder holds {have})"
        raise LogError(why, file=str(mf))
    try:
        manifest = json.loads(mf.read_text())
    except json.JSONDecodeError as e:
        raise LogError(f"malformed JSON: {e.msg} (line {e.lineno})", file=str(mf)) from None
    if not isinstance(manifest, dict):
        raise LogError("top level must be an object", file=str(mf))
    missing = [k for k in REQUIRED_KEYS if k not in manifest]
    if missing:
        raise LogError(f"missing key(s) {missing}", file=str(mf))
    if manifest["format"] != FORMAT:
        raise LogError(f"format {manifest['format']!r} is not {FORMAT!r}", file=str(mf), field="format")
    if manifest["format_version"] > FORMAT_VERSION:
        raise LogError(f"format_version {manifest['format_version']} is newer than this workbench reads "
                       f"({FORMAT_VERSION}); upgrade the workbench", file=str(mf), field="format_version")
    if manifest["builder"] not in BUILDERS:
        raise LogError(f"builder {manifest['builder']!r} is not one of {BUILDERS}", file=str(mf), field="builder")
    return manifest


def verify_files(root: str | os.PathLike, manifest: dict, *, hashes: bool = False) -> None:
    """Every file the manifest lists is present with its size (and, with ``hashes``, its sha256); raises
    :class:`LogError` naming the missing or changed files."""
    root = Path(root)
    missing, changed = [], []
    for rel, meta in manifest["files"].items():
        p = root / rel
        if not p.is_file():
            missing.append(rel)
        elif p.stat().st_size != meta["bytes"] or (hashes and _sha256(p) != meta["sha256"]):
            changed.append(rel)
    for what, names in (("missing", missing), ("changed since the build (size or sha256)", changed)):
        if names:
            more = f" and {len(names) - 10} more" if len(names) > 10 else ""
            raise LogError(f"{len(names)} file(s) listed in manifest.json are {what}: "
                           f"{', '.join(names[:10])}{more}", file=str(root / MANIFEST_FILE), field="files")


def verify_built_file(path: str | os.PathLike, *, hashes: bool = True, levels: int = 2) -> None:
    """``path`` is a file of a finished build (its folder or one of ``levels`` folders above holds the
    ``manifest.json`` that lists it) with the listed size and, with ``hashes``, sha256: what a consumer checks
    before training or evaluating on it. Raises :class:`LogError` naming the file otherwise."""
    path = Path(path)
    root = next((d for d in [path.parent, *path.parents][:levels + 1] if (d / MANIFEST_FILE).is_file()), None)
    if root is None:
        raise LogError("not part of a finished build: no manifest.json beside it or above it (an unfinished or "
                       "hand-made folder; rebuild it with `workbench build`)", file=str(path))
    meta = read_manifest(root)["files"].get(path.relative_to(root).as_posix())
    if meta is None:
        raise LogError("not listed in its build's manifest.json (added after the build?)", file=str(path))
    if path.stat().st_size != meta["bytes"] or (hashes and _sha256(path) != meta["sha256"]):
        raise LogError("changed since the build (size or sha256 differs from manifest.json): truncated or "
                       "edited; rebuild it", file=str(path))


# ------------------------------------------------------------------------------ timings, memory specifics

TIMINGS_FILE = "timings.json"  # wall-clock figures of a build: kept apart, never hashed, never compared
#: Keys of a stats dict (top level or one level down) that hold timings.
TIMING_KEYS = ("seconds", "records_per_s", "shards_s")


def split_timings(stats: dict) -> tuple[dict, dict]:
    """(stats without timings, the timings) for keys in :data:`TIMING_KEYS` at depth 1 or 2."""
    clean: dict = {}
    timings: dict = {}
    for k, v in stats.items():
        if k in TIMING_KEYS:
            timings[k] = v
        elif isinstance(v, dict) and any(t in v for t in TIMING_KEYS):
            clean[k] = {kk: vv for kk, vv in v.items() if kk not in TIMING_KEYS}
            timings[k] = {kk: vv for kk, vv in v.items() if kk in TIMING_KEYS}
        else:
            clean[k] = v
    return clean, timings


def merge_timings(stats: dict, timings: dict) -> dict:
    """The inverse of :func:`split_timings` (what a builder returns to its caller)."""
    out = dict(stats)
    for k, v in timings.items():
        out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) else v
    return out


def memory_manifest_info(out_dir: str | os.PathLike) -> dict:
    """What a memory-bank folder holds besides ``bank.jsonl`` (paths relative to the folder)."""
    out = Path(out_dir)

    def rel(sub: str, pattern: str) -> list[str]:
        return sorted(p.relative_to(out).as_posix() for p in (out / sub).glob(pattern)) if (out / sub).is_dir() else []

    return {"tokens": "tokens.npy" if (out / "tokens.npy").exists() else None, "sft": rel("sft", "*.jsonl"),
            "reflection": rel("reflection", "*.jsonl"), "leapad": rel("leapad", "*"),
            "timings": TIMINGS_FILE}


def fingerprint(settings: Any) -> str:
    """16 hex digits of sha256 over ``settings`` as sorted-key JSON: what a build's resumable state is keyed by,
    so a rerun with other settings never mixes its shards with these."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def item_ids_digest(items: Sequence[Any]) -> str:
    """sha256 of the planned work items (``split:item_id``, in order): the build covers exactly these."""
    return hashlib.sha256("\n".join(f"{i.split}:{i.item_id}" for i in items).encode()).hexdigest()


def settings_without(cfg: Any, *keys: str) -> dict:
    """``cfg`` as a dict without the options that do not change the rows (parallelism, overwrite, ...)."""
    d = to_dict(cfg)
    for k in keys:
        d.pop(k, None)
    return d
