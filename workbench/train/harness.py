"""The training harness every recipe shares: run folder, resolved config, logging, checkpoints, exact resume.

``workbench train recipes/X.yaml key=value ...`` reads the YAML's ``recipe:`` key, imports the recipe module
(``RECIPES`` or ``workbench.train.<name>``), builds its ``Config`` dataclass strictly (unknown keys are errors)
and calls ``module.train(cfg, run)``. A recipe module defines ``Config`` (with ``recipe: str`` and
``run: RunConfig`` fields) and ``train(cfg, run: Run) -> dict``.

A run folder (``run.output_dir``)::

    config.yaml          the resolved config; load_recipe_config(config.yaml) rebuilds it unchanged
    metrics.jsonl        one JSON object per logged step ({"step", "epoch", ...metrics}), cut back on resume
    tb/                  tensorboard events (when tensorboard is installed)
    checkpoints/         step-NNNNNNNN.pt (the last ``keep_checkpoints``) + latest.txt
    ...                  recipe outputs (e.g. encoder.safetensors)

A checkpoint holds the recipe's state (model, optimizer, scheduler, sampler position, ...) plus the python,
numpy and torch RNG states, so a resumed run continues exactly where it stopped. Only rank 0 writes.
"""

from __future__ import annotations

import dataclasses
import errno
import importlib
import json
import logging
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from workbench.config import load_config, load_yaml, save_config, to_dict
from workbench.errors import ConfigError, LogError
from workbench.fileio import OutputLock, atomic_path, write_text_atomic

log = logging.getLogger(__name__)

#: Recipe names -> modules (any other name is looked up as workbench.train.<name>).
RECIPES = {"scene_encoder": "workbench.train.encoder", "fast_llm": "workbench.train.llm", "vlm": "workbench.train.vlm"}
RESUME = ("auto", "never", "must")
#: Keys that may change between a run and its resumption.
SUMMARY_FILE = "summary.json"  # written when a run finishes
RESUME_FREE_KEYS = ("resume", "progress", "overwrite", "max_steps", "threads")


@dataclass
class RunConfig:
    output_dir: str = "runs/run"
    seed: int = 0
    resume: str = "auto"  # auto: continue from the latest checkpoint if any | never | must
    overwrite: bool = False  # with resume=never, replace an existing run folder
    log_every_steps: int = 10
    checkpoint_every_steps: int = 0  # 0: checkpoint at each epoch end only
    keep_checkpoints: int = 2
    max_steps: int = 0  # stop after this many optimizer steps in total (0: no limit; for tests and benches)
    tensorboard: bool = True
    progress: bool = True  # tqdm bar
    device: str = "auto"  # auto | cpu | cuda
    # torch CPU threads (0: torch's default, one per core). On a machine shared with other jobs, 1 avoids
    # OpenMP oversubscription, which can make 2-thread steps several times slower than 1-thread ones.
    threads: int = 0

    def validate(self) -> None:
        if self.resume not in RESUME:
            raise ConfigError(f"run.resume {self.resume!r} is not one of {RESUME}")
        if self.log_every_steps < 1 or self.keep_checkpoints < 1:
            raise ConfigError("run.log_every_steps and run.keep_checkpoints must be >= 1")


def recipe_module(name: str):
    mod = RECIPES.get(name, f"workbench.train.{name}")
    try:
        return importlib.import_module(mod)
    except ModuleNotFoundError as e:
        if e.name == mod:
            raise ConfigError(f"unknown recipe {name!r}; known: {sorted(RECIPES)}") from None
        raise


def load_recipe_config(source: str | os.PathLike | dict, overrides: list[str] | None = None):
    """(recipe module, its Config) from a recipe YAML (or dict) and ``key=value`` overrides."""
    data = source if isinstance(source, dict) else load_yaml(source)
    name = next((o.split("=", 1)[1] for o in overrides or [] if o.startswith("recipe=")), data.get("recipe"))
    if not name:
        raise ConfigError(f"{source}: no 'recipe:' key naming the recipe (e.g. recipe: scene_encoder)")
    mod = recipe_module(str(name))
    return mod, load_config(mod.Config, source, overrides)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    st = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: dict[str, Any]) -> None:
    random.setstate(st["python"])
    np.random.set_state(st["numpy"])
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def init_distributed(device: str) -> tuple[int, int]:
    """(rank, world size); starts the process group when launched by torchrun (gloo on CPU, nccl on GPU)."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    if ws > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device == "cuda" else "gloo")
    return (torch.distributed.get_rank(), ws) if ws > 1 else (0, 1)


def _config_diff(a: Any, b: Any, where: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _config_diff(a.get(k), b.get(k), f"{where}{k}.")]
    return [] if a == b else [f"{where[:-1]}: {a!r} -> {b!r}"]


class Run:
    """A run folder: config, metrics, tensorboard, checkpoints. Create with :meth:`open`."""

    def __init__(self, cfg: Any, rank: int = 0, world_size: int = 1):
        self.cfg = cfg
        self.run_cfg: RunConfig = cfg.run
        self.dir = Path(self.run_cfg.output_dir)
        self.ckpt_dir = self.dir / "checkpoints"
        self.rank, self.world_size = rank, world_size
        self.is_main = rank == 0
        self._tb = None
        self._threads_before = 0
        self._lock: OutputLock | None = None
        rc = self.run_cfg
        self.device = torch.device("cuda" if rc.device == "auto" and torch.cuda.is_available()
                                   else ("cpu" if rc.device == "auto" else rc.device))

    @classmethod
    def open(cls, cfg: Any) -> Run:
        rc: RunConfig = cfg.run
        device = "cuda" if rc.device == "auto" and torch.cuda.is_available() else rc.device.replace("auto", "cpu")
        rank, ws = init_distributed(device)
        run = cls(cfg, rank, ws)
        if run.is_main:  # one run per folder (the ranks of one DDP run share it through rank 0)
            run._lock = OutputLock(run.dir).acquire()
        try:
            run._prepare_folder()
        except BaseException:
            run.close()
            raise
        if ws > 1:
            torch.distributed.barrier()
        seed_everything(rc.seed + rank)
        if rc.threads > 0:
            run._threads_before = torch.get_num_threads()  # restored by close(): no process-wide side effect
            torch.set_num_threads(rc.threads)
        return run

    def _prepare_folder(self) -> None:
        """Check the folder against the config (resume, restart, refuse) and save the config."""
        cfg, rc = self.cfg, self.run_cfg
        have = self.latest_checkpoint() is not None
        if rc.resume == "must" and not have:
            raise ConfigError(f"{self.dir}: run.resume=must but there is no checkpoint to resume from")
        if self.is_main:
            saved = self.dir / "config.yaml"
            if saved.exists() and not have and rc.resume == "auto" and not (self.dir / SUMMARY_FILE).exists():
                _restart_unstarted(self.dir, saved, cfg)
            elif saved.exists() and (rc.resume == "never" or not have):
                if not rc.overwrite and any(self.dir.iterdir()):
                    raise ConfigError(f"{self.dir} already holds a run; resume it (run.resume=auto) or pass "
                                      "run.overwrite=true to start over")
            if saved.exists() and have and rc.resume != "never":
                old, new = load_yaml(saved), to_dict(cfg)
                diff = [d for d in _config_diff(old, new) if d.split(":")[0] not in
                        {f"run.{k}" for k in RESUME_FREE_KEYS}]
                if diff:
                    raise ConfigError(f"{saved}: resuming with a different config: {diff}")
            elif self.dir.exists() and rc.overwrite:
                shutil.rmtree(self.dir)
            self.dir.mkdir(parents=True, exist_ok=True)
            save_config(cfg, saved)

    # ---- logging -------------------------------------------------------------------------------------
    def log(self, step: int, metrics: dict[str, float], epoch: int | None = None) -> None:
        if not self.is_main:
            return
        row = {"step": step, **({"epoch": epoch} if epoch is not None else {}), **metrics}
        with open(self.dir / "metrics.jsonl", "a") as fh:
            fh.write(json.dumps(row) + "\n")
        tb = self._tensorboard()
        if tb is not None:
            for k, v in metrics.items():
                tb.add_scalar(k, v, step)

    def _tensorboard(self):
        if self._tb is None and self.run_cfg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                log.warning("tensorboard is not installed; metrics go to metrics.jsonl only")
                self.run_cfg.tensorboard = False
                return None
            self._tb = SummaryWriter(str(self.dir / "tb"))
        return self._tb

    def progress(self, total: int, initial: int = 0, desc: str = "train"):
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit="step",
                    disable=not (self.run_cfg.progress and self.is_main))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
        if self._threads_before:
            torch.set_num_threads(self._threads_before)
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    # ---- checkpoints ---------------------------------------------------------------------------------
    def latest_checkpoint(self) -> Path | None:
        p = self.ckpt_dir / "latest.txt"
        if not p.exists():
            return None
        path = self.ckpt_dir / p.read_text().strip()
        return path if path.exists() else None

    def save_checkpoint(self, state: dict[str, Any], step: int) -> Path | None:
        """Write ``state`` + RNG states as ``checkpoints/step-N.pt`` (atomically) and point latest.txt at it."""
        if not self.is_main:
            return None

        path = self.ckpt_dir / f"step-{step:08d}.pt"
        with atomic_path(path) as tmp:
            try:
                torch.save({**state, "step": step, "rng": rng_state()}, tmp)
            except RuntimeError as e:  # torch's writer reports a full disk as "[enforce fail at ...]"
                raise OSError(errno.ENOSPC if "enforce fail" in str(e) else errno.EIO,
                              f"could not write the checkpoint ({str(e).splitlines()[0][:120]})", str(path)) from None
        write_text_atomic(self.ckpt_dir / "latest.txt", path.name)
        for old in sorted(self.ckpt_dir.glob("step-*.pt"))[: -self.run_cfg.keep_checkpoints]:
            old.unlink()
        return path

    def load_checkpoint(self) -> dict[str, Any] | None:
        """The latest checkpoint (RNG restored, metrics.jsonl cut back to its step), or None to start fresh."""
        path = self.latest_checkpoint() if self.run_cfg.resume != "never" else None
        if path is None:
            return None
        state = torch.load(path, map_location="cpu", weights_only=False)
        set_rng_state(state["rng"])
        if self.rank:  # each rank had its own seed offset; keep them apart after resume too
            torch.manual_seed(self.run_cfg.seed + self.rank + state["step"])
        if self.is_main:
            self.cut_metrics(state["step"])
        log.info("resumed from %s (step %d)", path, state["step"])
        return state

    # For recipes whose trainer writes its own checkpoint folders (HF Trainer's checkpoint-N/): the harness
    # only keeps latest.txt pointing at the newest, so Run.open's resume rules apply to them unchanged.
    def mark_checkpoint(self, name: str) -> None:
        """Point ``checkpoints/latest.txt`` at ``checkpoints/NAME`` (a file or folder the recipe wrote)."""
        if self.is_main:
            write_text_atomic(self.ckpt_dir / "latest.txt", name)

    def resume_point(self) -> Path | None:
        """The latest checkpoint to resume from (None under run.resume=never or when there is none)."""
        return self.latest_checkpoint() if self.run_cfg.resume != "never" else None

    def cut_metrics(self, step: int) -> None:
        """Drop metrics.jsonl rows after ``step`` (a resumed run logs them again)."""
        if not self.is_main:
            return
        p = self.dir / "metrics.jsonl"
        if p.exists():
            keep = [json.dumps(r) for r in read_metrics(self.dir) if r["step"] <= step]
            write_text_atomic(p, "".join(ln + "\n" for ln in keep))


def read_metrics(run_dir: str | os.PathLike) -> list[dict]:
    """The rows of ``RUN/metrics.jsonl``. A torn last line (the run was killed while logging) is dropped with a
    warning; a malformed line before it is an error naming the file and line."""
    p = Path(run_dir) / "metrics.jsonl"
    if not p.exists():
        return []
    lines = p.read_text().splitlines()
    rows = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except ValueError:
            if i < len(lines):
                raise LogError("malformed metrics row", file=str(p), record=f"line {i}") from None
            log.warning("%s: dropped a torn last line (line %d; the run was killed while logging)", p, i)
    return rows


def _restart_unstarted(run_dir: Path, saved: Path, cfg: Any) -> None:
    """A run killed before its first checkpoint left a config and maybe some logs, nothing to resume from:
    the same config starts it again (a requeued job must not wedge); another config is refused."""
    diff = [d for d in _config_diff(load_yaml(saved), to_dict(cfg))
            if d.split(":")[0] not in {f"run.{k}" for k in RESUME_FREE_KEYS}]
    if diff:
        raise ConfigError(f"{saved}: {run_dir} holds an unfinished run with a different config: {diff}; pass "
                          "run.overwrite=true to replace it")
    log.warning("%s: the run stopped before its first checkpoint; starting it again", run_dir)
    for p in run_dir.iterdir():
        shutil.rmtree(p) if p.is_dir() else p.unlink()


def train(source: str | os.PathLike | dict, overrides: list[str] | None = None) -> dict:
    """Load the recipe config, open its run folder and run the recipe; returns the recipe's summary."""
    mod, cfg = load_recipe_config(source, overrides)
    if not any(f.name == "run" for f in dataclasses.fields(cfg)):
        raise ConfigError(f"recipe {cfg.recipe!r}: its Config has no 'run' section")
    run = Run.open(cfg)
    try:
        summary = mod.train(cfg, run)
        if run.is_main:  # the finished-run marker: a later run into the folder resumes nothing, restarts nothing
            write_text_atomic(run.dir / SUMMARY_FILE, json.dumps(summary, indent=1, default=str))
        return summary
    finally:
        run.close()
