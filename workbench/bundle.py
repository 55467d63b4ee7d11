"""The bundle on disk: its layout, its manifest and :func:`verify_bundle`, the check every loader runs.

``workbench export bundle`` (:mod:`workbench.export.bundle`) writes it, the closed loop
(:mod:`workbench.runner.bundle`) reads it; both take the layout from here. :func:`verify_bundle` refuses, with
an error naming the part and file, a missing manifest or part, a missing, truncated or modified file, a bundle
schema this workbench does not read, a prompt version other than the one this workbench renders (or than the
LLM's), and a bank whose token rows or width disagree with the bank records or the encoder.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from workbench.agent.prompts import PROMPT_VERSIONS
from workbench.config import load_config
from workbench.errors import WorkbenchError
from workbench.models.encoder import EncoderConfig

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
APPENDED = "memory/appended.jsonl"  # the runner's durable append log (mutable: not hashed)
PARTS = ("encoder", "memory", "llm")  # required; "vlm" is optional
METRIC = "cosine"
DEFAULT_K = 3  # memories per decision for an LLM that does not record the k it was trained on
INDEXES = ("exact", "faiss")


class BundleError(WorkbenchError):
    """A bundle that cannot be used: the message names the part and the file."""


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def _file_table(root: Path) -> dict[str, dict]:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and rel not in (MANIFEST, APPENDED) and not p.name.endswith(".lock"):  # a drive's log lock
            out[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
    return out


def _part(rel: str) -> str:
    return rel.split("/", 1)[0]


def verify_bundle(path: str | os.PathLike, *, check_hashes: bool = True) -> dict:
    """The manifest of a usable bundle; :class:`BundleError` naming the part and file otherwise."""
    root = Path(path)
    mf = root / MANIFEST
    if not mf.exists():
        raise BundleError(f"{root}: no {MANIFEST} (not a bundle, or an unfinished export)")
    try:
        manifest = json.loads(mf.read_text())
    except ValueError as e:
        raise BundleError(f"{mf}: malformed manifest: {e}") from None
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise BundleError(f"{mf}: bundle schema_version {manifest.get('schema_version')!r}; this workbench reads "
                          f"{SCHEMA_VERSION}")
    files = manifest.get("files") or {}
    for part in PARTS:
        if part not in (manifest.get("parts") or {}) or not any(_part(r) == part for r in files):
            raise BundleError(f"{root}: part {part!r} is missing from the bundle")
    for rel, meta in files.items():
        p = root / rel
        if not p.is_file():
            raise BundleError(f"part {_part(rel)}: file {rel} is missing from {root}")
        if p.stat().st_size != meta["bytes"]:
            raise BundleError(f"part {_part(rel)}: file {rel} is truncated or changed ({p.stat().st_size} bytes, "
                              f"manifest says {meta['bytes']})")
        if check_hashes and sha256_file(p) != meta["sha256"]:
            raise BundleError(f"part {_part(rel)}: file {rel} was modified (sha256 differs from the manifest)")
    version = manifest["prompt"]["version"]
    llm_version = manifest["parts"]["llm"].get("prompt_version")
    if version != llm_version or version not in PROMPT_VERSIONS.values():
        raise BundleError(f"part llm: prompt version mismatch: the bundle's LLM was trained on {llm_version!r} "
                          f"(manifest prompt {version!r}), this workbench renders {sorted(PROMPT_VERSIONS.values())}")
    _check_dims(root, manifest)
    return manifest


def _check_dims(root: Path, manifest: dict) -> None:
    enc_dim = load_config(EncoderConfig, root / "encoder" / "encoder.yaml").token_dim
    tokens = np.load(root / "memory" / "tokens.npy", mmap_mode="r")
    rows = sum(1 for line in open(root / "memory" / "bank.jsonl", encoding="utf-8") if line.strip())
    if tokens.ndim != 2 or tokens.shape[1] != enc_dim:
        raise BundleError(f"part memory: memory/tokens.npy has shape {tuple(tokens.shape)}, the encoder's tokens are "
                          f"{enc_dim}-d (bank and encoder must share one embedding space)")
    if tokens.shape[0] != rows:
        raise BundleError(f"part memory: memory/tokens.npy has {tokens.shape[0]} rows for {rows} bank records")
    if manifest["retrieval"].get("token_dim") != enc_dim:
        raise BundleError(f"part encoder: manifest retrieval.token_dim {manifest['retrieval'].get('token_dim')} != "
                          f"encoder token dim {enc_dim}")


def summary_text(manifest: dict, root: str | os.PathLike = "") -> str:
    """``workbench inspect BUNDLE``: the manifest in a few lines."""
    p, r = manifest["parts"], manifest["retrieval"]
    size = sum(f["bytes"] for f in manifest["files"].values())
    lines = [f"bundle      {root}  (schema {manifest['schema_version']}, workbench {manifest['workbench_version']}, "
             f"created {manifest['created_utc']})",
             f"files       {len(manifest['files'])} ({size / 1e6:.1f} MB), sha256 in manifest.json",
             f"encoder     {p['encoder']['source']}  token {p['encoder']['token_dim']}-d, "
             f"input {p['encoder']['image_size_px']} px",
             f"memory      {p['memory']['records']} records ({p['memory']['stats'].get('decisions')}), tokens recomputed "
             f"with this encoder",
             f"llm         {p['llm']['source']}  prompt {p['llm']['prompt_version']}",
             f"vlm         {p['vlm']['source'] if 'vlm' in p else 'none (D from ground truth templates)'}",
             f"retrieval   k={r['k']} ({r.get('k_source', 'requested')}; LLM trained at k={r.get('trained_k')}) "
             f"metric={r['metric']} index={r['index']} key={r['key']}",
             f"prompt      {manifest['prompt']['version']}; actions {' '.join(manifest['meta_actions'])}",
             f"ego state   {', '.join(manifest['ego_state_layout'])}"]
    appended = Path(root) / APPENDED
    if root and appended.exists():
        n = sum(1 for line in open(appended, encoding="utf-8") if line.endswith("\n"))
        lines.append(f"appended    {n} experience(s) written by the runner ({APPENDED})")
    return "\n".join(lines)
