"""The fingerprint of the simulator code a collection was recorded with, so a replay that parts from its log
can say whether other code is the likely cause.

``sim_fingerprint()`` is the sha256 of each module of :mod:`workbench.sim` that decides what happens in an
episode (the road and traffic, the ego's dynamics, the driving policies, the order of steps and observations)
and of the installed ``highway-env`` version, plus one digest over them all. The collector writes it beside
``collect_config.yaml`` (:data:`FINGERPRINT_FILE`); :func:`fingerprint_mismatch` compares a recorded one with
the running code. Reading nine small files costs well under a millisecond, so it is computed on each call.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
from pathlib import Path

from workbench.fileio import write_json_atomic

FINGERPRINT_FILE = "sim_fingerprint.json"
#: The modules whose source decides an episode given its seed, settings and actions. Left out: rendering
#: (``view``: the images, not the motion), collection bookkeeping (``recorder``, ``workers``, ``stats``) and
#: ``replay`` itself. The teacher's rules (``workbench.agent``) are out too: a replay applies the logged
#: decisions, so they never make it part from its log.
MODULES = ("ego", "env", "episode", "highway", "highway_config", "highway_paths", "highway_scene", "labels",
           "policies")
_SIM_DIR = Path(__file__).resolve().parent


def _highway_env_version() -> str | None:
    try:
        return importlib.metadata.version("highway-env")
    except importlib.metadata.PackageNotFoundError:
        return None


def sim_fingerprint() -> dict:
    """``{"sha256": digest of all, "modules": {"NAME.py": sha256 of its bytes}, "highway_env": version}``
    (a module missing from the install hashes as ``"missing"``)."""
    modules = {}
    for name in MODULES:
        path = _SIM_DIR / f"{name}.py"
        modules[path.name] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "missing"
    version = _highway_env_version()
    whole = hashlib.sha256(json.dumps({"modules": modules, "highway_env": version}, sort_keys=True).encode())
    return {"sha256": whole.hexdigest(), "modules": modules, "highway_env": version}


def fingerprint_mismatch(recorded: dict | None) -> str | None:
    """One line naming what differs between ``recorded`` and the running simulator code, or None when nothing
    does. None too when nothing was recorded (a collection made before fingerprints were written, or a native
    log not made by ``workbench collect``): the code may or may not differ, and a message on every replay of
    such a collection would say nothing."""
    if recorded is None:
        return None
    if not isinstance(recorded, dict) or not isinstance(recorded.get("modules"), dict):
        return "the collection's simulator fingerprint is unreadable, so its simulator code is unknown"
    now = sim_fingerprint()
    old_mods, new_mods = recorded["modules"], now["modules"]
    parts = []
    changed = sorted(k for k in set(old_mods) | set(new_mods) if old_mods.get(k) != new_mods.get(k))
    if changed:
        parts.append(f"{', '.join(changed)} differ{'s' if len(changed) == 1 else ''}")
    if recorded.get("highway_env") != now["highway_env"]:
        parts.append(f"highway-env {recorded.get('highway_env')} then, {now['highway_env']} now")
    if not parts and recorded.get("sha256") != now["sha256"]:
        parts.append(f"fingerprint {str(recorded.get('sha256'))[:12]} then, {now['sha256'][:12]} now")
    if not parts:
        return None
    return f"the collection was recorded with other simulator code ({'; '.join(parts)})"


def recorded_fingerprint(folder: str | os.PathLike) -> dict | None:
    """The fingerprint recorded for the collection at ``folder`` or for the episode folder ``folder`` (looked
    up beside it, as ``collect_config.yaml`` is); None when there is none. An unreadable file reads as ``{}``,
    which :func:`fingerprint_mismatch` reports as unreadable."""
    folder = Path(folder)
    for d in (folder, folder.parent):
        path = d / FINGERPRINT_FILE
        if path.is_file():
            try:
                value = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                return {}
            return value if isinstance(value, dict) else {}
    return None


def record_fingerprint(out: str | os.PathLike) -> str | None:
    """Write this code's fingerprint into the collection ``out`` unless one is there already; returns the
    mismatch (:func:`fingerprint_mismatch`) of the one kept. The first one is kept on a resume: it describes
    the episodes recorded first, and a resume under other code is the caller's to warn about."""
    path = Path(out) / FINGERPRINT_FILE
    if not path.is_file():
        write_json_atomic(path, sim_fingerprint())
        return None
    return fingerprint_mismatch(recorded_fingerprint(out))
