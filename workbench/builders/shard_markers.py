"""The state a resumable build keeps per shard: its ``.done`` marker (fingerprint, item digest, counts and the
sha256 of every file it wrote) and the checks a resumed build runs on it: a marker whose files are missing or
differ is a damaged shard, rebuilt rather than merged short; temp files of a killed run are swept."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

from workbench.errors import ConfigError

log = logging.getLogger(__name__)

SHARDS_DIR = "shards"
DATA_DIR = "data"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def read_marker(out: Path, shard: Any) -> dict | None:
    p = out / SHARDS_DIR / f"{shard.name}.done"
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None  # a torn marker cannot exist (atomic writes), but treat it as unfinished anyway


def sweep_temp(out: Path) -> None:
    # Temp files of a killed run (".NAME.tmp-PID-THREAD") are garbage: the final names are only renamed into.
    for d in (out / SHARDS_DIR, out / DATA_DIR):
        for p in d.glob(".*.tmp-*") if d.exists() else ():
            p.unlink(missing_ok=True)


def intact(out: Path, marker: dict) -> bool:
    """Every file a finished shard's marker lists is there with its sha256 (a damaged shard is rebuilt, never
    merged short)."""
    files = marker.get("sha256")
    if not isinstance(files, dict) or not files:
        return False
    return all((out / rel).is_file() and file_sha256(out / rel) == sha for rel, sha in files.items())


def load_markers(out: Path, shards: list[Any], fingerprint: str, overwrite: bool) -> dict[str, dict]:
    markers: dict[str, dict] = {}
    for sh in shards:
        m = read_marker(out, sh)
        if m is None or overwrite:
            continue
        if m.get("fingerprint") != fingerprint or m.get("items_digest") != sh.digest():
            raise ConfigError(f"{out} already holds shard {sh.name} built with other arguments or input; "
                              "use a new output folder or overwrite=true")
        if not intact(out, m):
            log.warning("%s: shard %s is damaged or incomplete (its files differ from its marker); rebuilding it",
                        out, sh.name)
            continue
        markers[sh.name] = m
    return markers
