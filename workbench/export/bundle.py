"""``workbench export bundle``: everything the closed loop needs, in one self-describing folder.

::

    BUNDLE/
      manifest.json            schema + workbench version, creation time, sha256 + size of every file, the ego-state
                               layout, the meta-actions, the box format, the prompt version + templates, retrieval
                               settings (k, metric, index), and the training config of each part
      encoder/                 encoder.safetensors + encoder.yaml (architecture) + preprocess.yaml + train_config.yaml
                               (``--dtype float16``: the encoder, the LLM and the tokens in half precision,
                               ``weights_dtype`` in the manifest; the runner computes in float32)
      memory/                  bank.jsonl, tokens.npy (recomputed with *this* encoder at export, so bank and live
                               queries share one embedding space), stats.json, config.yaml (the bank's build),
                               index.faiss (with --index faiss); appended.jsonl: experiences the runner adds
                               (reflection), the one file that changes after export and so is not hashed
      llm/                     the fast LLM as ``workbench export model`` writes it (merged weights, tokenizer,
                               chat template, generation config, workbench_export.json with its prompt version)
      vlm/                     optional: a VLM folder, copied as given (recorded; the runner does not use it yet)

The folder is written beside its target and renamed into place, so a killed export leaves no half bundle
under the final name. The layout and :func:`workbench.bundle.verify_bundle`, the check every loader runs, are
in :mod:`workbench.bundle`.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

import workbench
from workbench.agent.memory import MemoryBank
from workbench.agent.prompts import PROMPT_VERSIONS, layout_of, system_prompt, user_prompt
from workbench.agent.vocabulary import META_ACTIONS
from workbench.bundle import DEFAULT_K, INDEXES, MANIFEST, METRIC, SCHEMA_VERSION, BundleError, _file_table
from workbench.config import load_yaml
from workbench.data import MemoryDataset, load_dataset_dir
from workbench.errors import ConfigError
from workbench.export.check import EXPORT_INFO
from workbench.export.model import export_model
from workbench.logs.schema import EGO_STATE_LAYOUT
from workbench.models.embed import FrameEmbedder, bank_tokens
from workbench.models.encoder_io import CONFIG_FILE, PREPROCESS_FILE, WEIGHTS_FILE


def _yaml_or_none(path: Path) -> Any:
    return load_yaml(path) if path.exists() else None


def prompt_templates(version: str) -> dict:
    """The prompt as the runner renders it in the layout of ``version`` (system prompt; the user turn's layout
    shown on placeholder text through the shared ``agent.prompts`` functions, never a copy of them)."""
    layout = layout_of(version)

    class _S:
        description, ego_text, reasoning, decision = "<D>", "<ego state>", "<R>", "<S>"

    class _Q:
        description, ego_text, reasoning, decision = "<current D>", "<current ego state>", "", None

    return {"version": version, "layout": layout, "system_prompt": system_prompt(layout),
            "user_turn_layout": user_prompt(_Q(), [_S()], layout), "answer_format": "## Reasoning\n<R>\n## Decision\n<ACTION>"}


#: the weights' precision in the bundle: ``float16`` halves the encoder, the LLM and the bank's tokens (the
#: runner computes in float32 either way; the tokens are recomputed with the rounded encoder)
WEIGHT_DTYPES = ("float32", "float16")


def halve_safetensors(path: Path) -> None:
    """Rewrite a safetensors file with its float32 tensors in float16 (metadata kept)."""
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata()
        tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    cast = {k: v.half() if v.dtype == torch.float32 else v for k, v in tensors.items()}
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    save_file({k: v.contiguous() for k, v in cast.items()}, str(tmp), metadata=meta)
    os.replace(tmp, path)


def _export_encoder(run: Path, out: Path, dtype: str = "float32") -> tuple[Any, dict]:
    files = (WEIGHTS_FILE, CONFIG_FILE, PREPROCESS_FILE)
    if not all((run / f).exists() for f in files):
        raise ConfigError(f"{run}: not a finished scene-encoder run (needs {' + '.join(files)})")
    out.mkdir(parents=True)
    for f in files:
        shutil.copy2(run / f, out / f)
    if dtype == "float16":
        halve_safetensors(out / WEIGHTS_FILE)
    if (run / "config.yaml").exists():
        shutil.copy2(run / "config.yaml", out / "train_config.yaml")
    embedder = FrameEmbedder.from_folder(out)
    info = {"source": str(run), "token_dim": embedder.dim, "crop_margin": embedder.crop_margin,
            "image_size_px": embedder.encoder.cfg.image_size_px, "architecture": _yaml_or_none(out / "encoder.yaml"),
            "train_config": _yaml_or_none(out / "train_config.yaml")}
    return embedder, info


def _export_memory(memory: Path, embedder: Any, out: Path, index: str, dtype: str = "float32") -> dict:
    # A truncated or hand-edited bank must not be sealed into a bundle that then verifies as whole.
    if not isinstance(load_dataset_dir(memory, verify_hashes=True), MemoryDataset):
        raise ConfigError(f"--memory {memory}: not a memory bank (workbench build memory)")
    bank = MemoryBank.load(memory)
    tokens = bank_tokens(memory, embedder, bank.experiences)
    bank.attach_tokens(tokens)
    bank.save(out, tokens_dtype=dtype)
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


def _export_llm(llm: Path, out: Path, smoke_data: str | None, dtype: str = "float32") -> dict:
    if (llm / EXPORT_INFO).exists():  # already exported: copy as is
        shutil.copytree(llm, out)
        export = json.loads((out / EXPORT_INFO).read_text())
    else:
        export = export_model(str(llm), str(out), merge=True, smoke_data=smoke_data)
    if dtype == "float16":
        for f in sorted(out.glob("*.safetensors")):
            halve_safetensors(f)
    if not export.get("merged", True):
        raise ConfigError(f"{llm}: the bundle needs merged weights (export the model with --merge)")
    src = Path(export.get("source") or llm)  # RUN/model (or a checkpoint): the run's config is beside it
    run_cfg = next((c for c in (src.parent / "config.yaml", src.parent.parent / "config.yaml") if c.exists()), None)
    return {"source": str(llm), "prompt_version": export.get("prompt_version"), "trained_k": export.get("k"),
            "export": export, "train_config": _yaml_or_none(run_cfg) if run_cfg else None}


def retrieval_k(requested: int | None, trained_k: int | None) -> tuple[int, str]:
    """(k, where it came from): the k the LLM was trained on unless one is asked for; an LLM that records no k
    (an older export) retrieves ``DEFAULT_K`` and says so."""
    if requested is not None:
        return requested, "requested" if trained_k is None or requested == trained_k else "requested (differs from training)"
    if trained_k is None:
        return DEFAULT_K, "default (the LLM records no k)"
    return int(trained_k), "llm"


def export_bundle(encoder: str | os.PathLike, memory: str | os.PathLike, llm: str | os.PathLike,
                  out: str | os.PathLike, *, vlm: str | os.PathLike | None = None, k: int | None = None,
                  index: str = "exact", dtype: str = "float32",
                  overwrite: bool = False, smoke_data: str | None = None) -> dict:
    """Write the bundle (module docstring); returns its manifest. ``dtype``: :data:`WEIGHT_DTYPES`."""
    if index not in INDEXES:
        raise ConfigError(f"--index {index!r} is not one of {INDEXES}")
    if dtype not in WEIGHT_DTYPES:
        raise ConfigError(f"--dtype {dtype!r} is not one of {WEIGHT_DTYPES}")
    if k is not None and k < 0:
        raise ConfigError(f"k must be >= 0, got {k}")
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"{out} is not empty; pass --overwrite to replace it")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        embedder, enc_info = _export_encoder(Path(encoder), tmp / "encoder", dtype)
        mem_info = _export_memory(Path(memory), embedder, tmp / "memory", index, dtype)
        llm_info = _export_llm(Path(llm), tmp / "llm", smoke_data, dtype)
        if llm_info["prompt_version"] not in PROMPT_VERSIONS.values():
            raise BundleError(f"part llm ({llm}): trained on prompt version {llm_info['prompt_version']!r}, this "
                              f"workbench renders {sorted(PROMPT_VERSIONS.values())}; retrain or export with the "
                              "matching workbench")
        k, k_source = retrieval_k(k, llm_info["trained_k"])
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
            "retrieval": {"k": k, "k_source": k_source, "trained_k": llm_info["trained_k"], "metric": METRIC, "index": index, "key": "tokens", "token_dim": enc_info["token_dim"]},
            "perception": "vlm" if vlm else "ground_truth_templates", "weights_dtype": dtype,
            "parts": parts, "files": _file_table(tmp)}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, default=str))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest
