"""``workbench export bundle``: everything the closed loop needs, in one self-describing folder.

::

    BUNDLE/
      manifest.json            schema + workbench version, creation time, sha256 + size of every file, the ego-state
                               layout, the meta-actions, the box format, the prompt version + templates, retrieval
                               settings (k, metric, index), and the training config of each part
      encoder/                 encoder.safetensors + encoder.yaml (architecture) + train_config.yaml (the run's)
      memory/                  bank.jsonl, tokens.npy (recomputed with *this* encoder at export, so bank and live
                               queries share one embedding space), stats.json, config.yaml (the bank's build),
                               index.faiss (with --index faiss); appended.jsonl: experiences the runner adds
                               (reflection), the one file that changes after export and so is not hashed
      llm/                     the fast LLM as ``workbench export model`` writes it (merged weights, tokenizer,
                               chat template, generation config, workbench_export.json with its prompt version)
      vlm/                     optional: a VLM folder, copied as given (recorded; the runner does not use it yet)

The folder is written beside its target and renamed into place, so a killed export leaves no half bundle
under the final name. :func:`verify_bundle` is what every loader calls: it refuses, with an error naming the
part and file, a missing manifest or part, a missing, truncated or modified file, a bundle schema this
workbench does not read, a prompt version other than the one this workbench renders (or than the LLM's),
and a bank whose token rows or width disagree with the bank records or the encoder.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from workbench.errors import ConfigError, WorkbenchError

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
APPENDED = "memory/appended.jsonl"  # the runner's durable append log (mutable: not hashed)
PARTS = ("encoder", "memory", "llm")  # required; "vlm" is optional
METRIC = "cosine"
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
        if p.is_file() and rel not in (MANIFEST, APPENDED):
            out[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
    return out


def _yaml_or_none(path: Path) -> Any:
    from workbench.config import load_yaml

    return load_yaml(path) if path.exists() else None


def prompt_templates(version: str) -> dict:
    """The prompt as the runner renders it in the layout of ``version`` (system prompt; the user turn's layout
    shown on placeholder text through the shared ``runtime.prompts`` functions, never a copy of them)."""
    from workbench.runtime.prompts import layout_of, system_prompt, user_prompt

    layout = layout_of(version)

    class _S:
        description, ego_text, reasoning, decision = "<D>", "<ego state>", "<R>", "<S>"

    class _Q:
        description, ego_text, reasoning, decision = "<current D>", "<current ego state>", "", None

    return {"version": version, "layout": layout, "system_prompt": system_prompt(layout),
            "user_turn_layout": user_prompt(_Q(), [_S()], layout), "answer_format": "## Reasoning\n<R>\n## Decision\n<ACTION>"}


def _export_encoder(run: Path, out: Path) -> tuple[Any, dict]:
    from workbench.evaluate.embed import FrameEmbedder

    if not (run / "encoder.safetensors").exists() or not (run / "encoder.yaml").exists():
        raise ConfigError(f"{run}: not a finished scene-encoder run (needs encoder.safetensors + encoder.yaml)")
    out.mkdir(parents=True)
    shutil.copy2(run / "encoder.safetensors", out / "encoder.safetensors")
    shutil.copy2(run / "encoder.yaml", out / "encoder.yaml")
    if (run / "config.yaml").exists():
        shutil.copy2(run / "config.yaml", out / "train_config.yaml")
    embedder = FrameEmbedder.from_run(run)
    info = {"source": str(run), "token_dim": embedder.dim, "crop_margin": embedder.crop_margin,
            "image_size_px": embedder.encoder.cfg.image_size_px, "architecture": _yaml_or_none(out / "encoder.yaml"),
            "train_config": _yaml_or_none(out / "train_config.yaml")}
    return embedder, info


def _export_memory(memory: Path, embedder: Any, out: Path, index: str) -> dict:
    import numpy as np

    from workbench.evaluate.embed import bank_tokens
    from workbench.runtime.memory import MemoryBank

    bank = MemoryBank.load(memory)
    tokens = bank_tokens(memory, embedder, bank.experiences)
    bank.attach_tokens(tokens)
    bank.save(out)
    if (memory / "config.yaml").exists():
        shutil.copy2(memory / "config.yaml", out / "config.yaml")
    if index == "faiss":
        import faiss

        norm = tokens / np.maximum(np.linalg.norm(tokens, axis=1, keepdims=True), 1e-12)
        ix = faiss.IndexFlatIP(tokens.shape[1])
        ix.add(norm.astype(np.float32))
        faiss.write_index(ix, str(out / "index.faiss"))
    return {"source": str(memory), "records": len(bank), "token_rows": int(tokens.shape[0]),
            "token_dim": int(tokens.shape[1]), "bank_prompt_version": bank.stats.get("prompt_version"),
            "stats": bank.compute_stats(), "build_config": _yaml_or_none(out / "config.yaml")}


def _export_llm(llm: Path, out: Path, smoke_data: str | None) -> dict:
    from workbench.export.model import EXPORT_INFO, export_model

    if (llm / EXPORT_INFO).exists():  # already exported: copy as is
        shutil.copytree(llm, out)
        export = json.loads((out / EXPORT_INFO).read_text())
    else:
        export = export_model(str(llm), str(out), merge=True, smoke_data=smoke_data)
    if not export.get("merged", True):
        raise ConfigError(f"{llm}: the bundle needs merged weights (export the model with --merge)")
    src = Path(export.get("source") or llm)  # RUN/model (or a checkpoint): the run's config is beside it
    run_cfg = next((c for c in (src.parent / "config.yaml", src.parent.parent / "config.yaml") if c.exists()), None)
    return {"source": str(llm), "prompt_version": export.get("prompt_version"), "export": export,
            "train_config": _yaml_or_none(run_cfg) if run_cfg else None}


def export_bundle(encoder: str | os.PathLike, memory: str | os.PathLike, llm: str | os.PathLike,
                  out: str | os.PathLike, *, vlm: str | os.PathLike | None = None, k: int = 3, index: str = "exact",
                  overwrite: bool = False, smoke_data: str | None = None) -> dict:
    """Write the bundle (module docstring); returns its manifest."""
    import workbench
    from workbench.logs.schema import EGO_STATE_LAYOUT
    from workbench.runtime.prompts import PROMPT_VERSIONS
    from workbench.runtime.vocabulary import META_ACTIONS

    if index not in INDEXES:
        raise ConfigError(f"--index {index!r} is not one of {INDEXES}")
    if k < 0:
        raise ConfigError(f"k must be >= 0, got {k}")
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"{out} is not empty; pass --overwrite to replace it")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        embedder, enc_info = _export_encoder(Path(encoder), tmp / "encoder")
        mem_info = _export_memory(Path(memory), embedder, tmp / "memory", index)
        llm_info = _export_llm(Path(llm), tmp / "llm", smoke_data)
        if llm_info["prompt_version"] not in PROMPT_VERSIONS.values():
            raise BundleError(f"part llm ({llm}): trained on prompt version {llm_info['prompt_version']!r}, this "
                              f"workbench renders {sorted(PROMPT_VERSIONS.values())}; retrain or export with the "
                              "matching workbench")
        parts = {"encoder": enc_info, "memory": mem_info, "llm": llm_info}
        if vlm:
            shutil.copytree(vlm, tmp / "vlm")
            parts["vlm"] = {"source": str(vlm), "used_by_runner": False}
        manifest = {
            "schema_version": SCHEMA_VERSION, "workbench_version": workbench.__version__,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "ego_state_layout": list(EGO_STATE_LAYOUT), "meta_actions": list(META_ACTIONS),
            "box_format": "none" if not vlm else "as the vlm part's training data",
            "prompt": prompt_templates(llm_info["prompt_version"]),
            "retrieval": {"k": k, "metric": METRIC, "index": index, "key": "tokens", "token_dim": enc_info["token_dim"]},
            "perception": "vlm" if vlm else "ground_truth_templates",
            "parts": parts, "files": _file_table(tmp)}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, default=str))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _part(rel: str) -> str:
    return rel.split("/", 1)[0]


def verify_bundle(path: str | os.PathLike, *, check_hashes: bool = True) -> dict:
    """The manifest of a usable bundle; :class:`BundleError` naming the part and file otherwise."""
    import numpy as np

    from workbench.runtime.prompts import PROMPT_VERSIONS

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
    _check_dims(root, manifest, np)
    return manifest


def _check_dims(root: Path, manifest: dict, np) -> None:
    from workbench.config import load_config
    from workbench.models.encoder import EncoderConfig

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
             f"retrieval   k={r['k']} metric={r['metric']} index={r['index']} key={r['key']}",
             f"prompt      {manifest['prompt']['version']}; actions {' '.join(manifest['meta_actions'])}",
             f"ego state   {', '.join(manifest['ego_state_layout'])}"]
    appended = Path(root) / APPENDED
    if root and appended.exists():
        n = sum(1 for line in open(appended, encoding="utf-8") if line.endswith("\n"))
        lines.append(f"appended    {n} experience(s) written by the runner ({APPENDED})")
    return "\n".join(lines)
