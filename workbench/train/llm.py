"""Recipe ``fast_llm``: SFT of the fast system's LLM on the memory builder's few-shot examples, with TRL's
``SFTTrainer`` (LoRA through PEFT, or full fine-tuning), in the harness's run folder.

``workbench train recipes/fast_llm_qwen15_1p8b_lora.yaml model.path=DIR data.dataset=OUT/sft`` (multi-GPU:
``accelerate launch --config_file recipes/accelerate/ddp.yaml -m workbench.cli train ...`` or ``torchrun``).

* Model: ``model.path`` — a local checkpoint directory (nothing is fetched; ``trust_remote_code`` only when
  the recipe says so) — or ``model.from_scratch: true``: a small Qwen2 (``model.scratch``) with a BPE
  trained on the training split's text (``workbench/train/llm_scratch.py``), the CPU recipe.
* Data: the prompt/completion view of ``workbench/train/sft_data.py``: loss on the answer and its stop token
  only, for any chat template. Over-long examples are dropped and counted, never truncated.
* Batch: ``optim.global_batch_size`` = per-device batch × gradient accumulation × processes; the
  accumulation is derived, so a recipe keeps its global batch on any number of GPUs.
* Run folder (``workbench/train/harness.py``): ``config.yaml``, ``metrics.jsonl`` + ``tb/`` (every Trainer log
  goes through ``Run.log``), ``checkpoints/checkpoint-N`` (Trainer checkpoints: weights or adapter,
  optimizer, scheduler, RNG, data position; ``latest.txt`` names the newest), ``model/`` (final weights or
  adapter, tokenizer with its chat template, ``workbench_model.json`` with the prompt version), and
  ``summary.json``. ``run.resume=auto`` continues from the latest checkpoint; ``run.max_steps`` stops early
  without changing the schedule, so a stopped-and-resumed run follows the uninterrupted loss curve.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from transformers import TrainerCallback

from workbench.agent.prompts import PROMPT_VERSION
from workbench.errors import ConfigError
from workbench.fileio import publish_dir, staged_dir, write_json_atomic
from workbench.train import sft_data
from workbench.train.harness import Run, RunConfig
from workbench.train.llm_scratch import ScratchModelConfig, build_model, train_tokenizer
from workbench.train.padding import drop_right_padding_mask
from workbench.train.sampling import with_mega_batches
from workbench.train.token_loss import AnswerLossSFTTrainer, digit_token_weights

log = logging.getLogger(__name__)
MODEL_DIR = "model"
MODEL_INFO = "workbench_model.json"
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


@dataclass
class ModelConfig:
    path: str = ""  # local directory of a downloaded checkpoint (e.g. Qwen1.5-1.8B-Chat); never fetched
    from_scratch: bool = False  # a fresh Qwen2 of `scratch` sizes + a BPE trained on the training text
    scratch: ScratchModelConfig = field(default_factory=ScratchModelConfig)
    trust_remote_code: bool = False
    dtype: str = "float32"  # weights as loaded: float32 | bfloat16 | float16
    attn_implementation: str = "sdpa"

    def validate(self) -> None:
        if bool(self.path) == self.from_scratch:
            raise ConfigError("model: give exactly one of model.path=DIR or model.from_scratch=true")
        if self.dtype not in DTYPES:
            raise ConfigError(f"model.dtype {self.dtype!r} is not one of {sorted(DTYPES)}")


@dataclass
class LoraConfig:
    enabled: bool = True  # false: full fine-tuning
    r: int = 8
    alpha: int = 16
    dropout: float = 0.05
    target_modules: list[str] = field(default_factory=lambda: ["q_proj", "k_proj", "v_proj", "o_proj",
                                                               "gate_proj", "up_proj", "down_proj"])


@dataclass
class DataConfig:
    dataset: str = ""  # SFT folder (OUT/sft of workbench build memory --fewshot, or OUT itself)
    train_split: str = "train"
    eval_split: str = ""  # held-out loss at each epoch end ("" off)
    eval_max_examples: int = 64
    max_length: int = 2048  # tokens of prompt + answer; longer examples are dropped (counted in summary.json)
    max_examples: int = 0  # first N training rows (0: all)
    # sqrt: repeat each decision's rows round(sqrt(n_most / n)) times (at most balance_max_repeat), so the rare
    # actions weigh more; an epoch is then one pass over the repeated rows (summary.json: balance_repeats)
    balance: Literal["none", "sqrt"] = "none"
    balance_max_repeat: int = 4
    # true: the prompt is under the loss too (LLaMA-Factory's train_on_prompt); false (every recipe): the answer
    # and its stop token only. The CPU recipe scores lower with it (docs/results.md)
    train_on_prompt: bool = False


@dataclass
class OptimConfig:
    lr: float = 1e-5
    adam_beta1: float = 0.9
    adam_beta2: float = 0.95
    weight_decay: float = 0.0
    schedule: str = "cosine"  # a transformers scheduler name (cosine, linear, constant, ...)
    warmup_steps: float = 0.0  # steps, or a ratio of all steps when < 1
    global_batch_size: int = 8  # per_device_batch_size x gradient accumulation x processes
    per_device_batch_size: int = 1
    epochs: float = 5.0
    max_grad_norm: float = 1.0

    def validate(self) -> None:
        if self.global_batch_size < 1 or self.per_device_batch_size < 1 or self.epochs <= 0:
            raise ConfigError("optim: batch sizes must be >= 1 and epochs > 0")


@dataclass
class TrainConfig:
    bf16: bool = False  # needs a GPU; leave false on CPU
    gradient_checkpointing: bool = False
    dataloader_workers: int = 0
    # group_by_length: batches of similar length (transformers' LengthGroupedSampler): ~22 % of a random batch of
    # memory SFT examples is padding; the CPU recipe's step took 0.45 s instead of 0.62 s. random: plain shuffling
    sampling: Literal["random", "group_by_length"] = "random"
    # > 0 with group_by_length: sort mega-batches of this many batches, not 50 (workbench/train/sampling.py)
    group_batches: int = 0
    # < 1: the answer's digit tokens weigh this much in the loss (workbench/train/token_loss.py says why)
    digit_loss_weight: float = 1.0
    # true: right-padded batches run without the padding mask, the same loss (workbench/train/padding.py says why)
    drop_padding_mask: bool = False
    # true: the LM head projects the answer positions only, the same loss (workbench/train/token_loss.py says why)
    answer_logits_only: bool = False

    def validate(self) -> None:
        if self.digit_loss_weight < 0:
            raise ConfigError(f"train.digit_loss_weight must be >= 0, got {self.digit_loss_weight}")
        if self.group_batches < 0 or (self.group_batches and self.sampling != "group_by_length"):
            raise ConfigError(f"train.group_batches={self.group_batches} needs train.sampling=group_by_length "
                              "and a value >= 1 (0: transformers' mega-batches of 50 batches)")


@dataclass
class Config:
    recipe: str = "fast_llm"
    run: RunConfig = field(default_factory=lambda: RunConfig(output_dir="runs/fast_llm"))
    model: ModelConfig = field(default_factory=ModelConfig)
    lora: LoraConfig = field(default_factory=LoraConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


# ------------------------------------------------------------------------------------------- model + data
def load_tokenizer_and_model(cfg: Config, run: Run, train_rows: list[dict]) -> tuple[Any, Any]:
    """(tokenizer, model): from ``model.path``, or built from scratch (tokenizer kept in the run folder so a
    resumed run reuses it)."""
    from transformers import AutoModelForCausalLM, AutoTokenizer

    m = cfg.model
    if m.from_scratch:
        tok_dir = run.dir / "tokenizer"
        if run.is_main and not (tok_dir / "tokenizer.json").exists():
            texts = list(dict.fromkeys(msg["content"] for r in train_rows for msg in r["messages"]))
            train_tokenizer(texts[: m.scratch.tokenizer_texts or None], tok_dir, m.scratch.vocab_size)
        if run.world_size > 1:
            torch.distributed.barrier()
        tok = AutoTokenizer.from_pretrained(tok_dir)
        return tok, build_model(m.scratch, tok, seed=cfg.run.seed).to(DTYPES[m.dtype])
    path = Path(m.path)
    if not (path / "config.json").exists():
        raise ConfigError(f"model.path {m.path!r}: not a local checkpoint directory with config.json "
                          "(nothing is downloaded; point it at the downloaded model)")
    tok = AutoTokenizer.from_pretrained(path, trust_remote_code=m.trust_remote_code, local_files_only=True)
    model = AutoModelForCausalLM.from_pretrained(path, dtype=DTYPES[m.dtype], trust_remote_code=m.trust_remote_code,
                                                 local_files_only=True, attn_implementation=m.attn_implementation)
    return tok, model


def peft_config(cfg: LoraConfig) -> Any:
    from peft import LoraConfig as PeftLora

    return PeftLora(r=cfg.r, lora_alpha=cfg.alpha, lora_dropout=cfg.dropout, target_modules=list(cfg.target_modules),
                    task_type="CAUSAL_LM", bias="none")


def make_datasets(cfg: Config, tok: Any, rows: list[dict]) -> tuple[Any, Any, dict]:
    """(train Dataset, eval Dataset or None, counts) of prompt/completion examples."""
    import datasets

    d = cfg.data
    train, lengths = sft_data.drop_overlong(sft_data.prompt_completion(rows, tok), tok, d.max_length)
    if not train:
        raise ConfigError(f"{d.dataset}: every training example is longer than data.max_length={d.max_length}")
    counts: dict[str, Any] = {"train_examples": len(train), "dropped_overlong": len(rows) - len(train),
                              "tokens_mean": round(sum(lengths) / len(lengths), 1), "tokens_max": max(lengths)}
    if d.balance == "sqrt":
        by_id = {str(r["id"]): r for r in rows}
        decisions = sft_data.target_decisions([by_id[e["id"]] for e in train],
                                              sft_data.sft_file(d.dataset, d.train_split))
        train, counts["balance_repeats"] = sft_data.balance_repeats(train, decisions, d.balance_max_repeat)
        counts["unique_train_examples"], counts["train_examples"] = counts["train_examples"], len(train)
    ev = None
    if d.eval_split:
        erows = sft_data.load_sft_rows(d.dataset, d.eval_split, d.eval_max_examples)
        ev_list, _ = sft_data.drop_overlong(sft_data.prompt_completion(erows, tok), tok, d.max_length)
        ev = datasets.Dataset.from_list(ev_list) if ev_list else None
        counts["eval_examples"] = len(ev_list)
    return datasets.Dataset.from_list(train), ev, counts


def grad_accumulation(o: OptimConfig, world_size: int) -> int:
    per_step = o.per_device_batch_size * world_size
    if o.global_batch_size % per_step:
        raise ConfigError(f"optim.global_batch_size {o.global_batch_size} is not a multiple of per_device_batch_size "
                          f"{o.per_device_batch_size} x {world_size} process(es)")
    return o.global_batch_size // per_step


def sft_config(cfg: Config, run: Run, train_on_prompt: bool = False) -> Any:
    """TRL's SFTConfig of ``cfg`` (the VLM recipe's too); ``train_on_prompt``: the prompt under the loss as well."""
    from trl import SFTConfig

    o, t, rc = cfg.optim, cfg.train, cfg.run
    if t.bf16 and run.device.type != "cuda":
        raise ConfigError("train.bf16=true needs a CUDA device; pass train.bf16=false on CPU")
    every = rc.checkpoint_every_steps
    return SFTConfig(
        output_dir=str(run.ckpt_dir), seed=rc.seed, data_seed=rc.seed, learning_rate=o.lr, adam_beta1=o.adam_beta1,
        adam_beta2=o.adam_beta2, weight_decay=o.weight_decay, lr_scheduler_type=o.schedule,
        warmup_steps=o.warmup_steps, per_device_train_batch_size=o.per_device_batch_size,
        per_device_eval_batch_size=o.per_device_batch_size,
        gradient_accumulation_steps=grad_accumulation(o, run.world_size), num_train_epochs=o.epochs,
        max_grad_norm=o.max_grad_norm, bf16=t.bf16, fp16=False, activation_checkpointing=t.gradient_checkpointing,
        optim="adamw_torch", logging_steps=rc.log_every_steps, save_strategy="steps" if every else "epoch",
        save_steps=every or 500, save_total_limit=rc.keep_checkpoints, report_to="none",
        disable_tqdm=not (rc.progress and run.is_main), use_cpu=run.device.type == "cpu",
        dataloader_num_workers=t.dataloader_workers, train_sampling_strategy=t.sampling,
        eval_strategy="epoch" if cfg.data.eval_split else "no",
        max_length=None, completion_only_loss=not train_on_prompt, packing=False, dataset_num_proc=None,
        ddp_find_unused_parameters=False if run.world_size > 1 else None)


class HarnessCallback(TrainerCallback):
    """Trainer logs -> ``Run.log``; checkpoint saves -> ``checkpoints/latest.txt``; ``run.max_steps`` -> stop
    (with a checkpoint) without touching the schedule. Also times each optimizer step (for the bench)."""

    def __init__(self, run: Run, max_steps: int):
        self.run, self.max_steps = run, max_steps
        self.step_s: list[float] = []
        self._t = 0.0
        self.stopped_early = False

    def on_step_begin(self, args, state, control, **kw):
        self._t = time.perf_counter()

    def on_step_end(self, args, state, control, **kw):
        self.step_s.append(time.perf_counter() - self._t)
        if self.max_steps and state.global_step >= self.max_steps:
            control.should_save = control.should_training_stop = True
            self.stopped_early = state.global_step < state.max_steps
        return control

    def on_log(self, args, state, control, logs=None, **kw):
        vals = {k: float(v) for k, v in (logs or {}).items() if isinstance(v, (int, float)) and k != "epoch"}
        if vals:
            self.run.log(state.global_step, vals, epoch=round(float(state.epoch or 0), 4))

    def on_save(self, args, state, control, **kw):
        self.run.mark_checkpoint(f"checkpoint-{state.global_step}")


def build_trainer(cfg: Config, run: Run) -> tuple[Any, HarnessCallback, dict]:
    """(SFTTrainer, its harness callback, data counts) for ``cfg`` in ``run``."""
    from trl import SFTTrainer

    if not cfg.data.dataset:
        raise ConfigError("data.dataset: name the SFT folder to train on (data.dataset=OUT/sft)")
    rows = sft_data.load_sft_rows(cfg.data.dataset, cfg.data.train_split, cfg.data.max_examples)
    layout = sft_data.prompt_layout(rows, cfg.data.dataset)  # data the agent layer cannot render: an error now
    version = sft_data.prompt_version(rows)
    tok, model = load_tokenizer_and_model(cfg, run, rows)
    if tok.pad_token is None:
        tok.pad_token = tok.eos_token
    train_ds, eval_ds, counts = make_datasets(cfg, tok, rows)
    counts["prompt_version"] = version
    counts["prompt_layout"] = layout
    counts.update(sft_data.exemplar_counts(rows))
    cb = HarnessCallback(run, cfg.run.max_steps)
    kwargs: dict[str, Any] = {}
    trainer_cls = SFTTrainer
    if cfg.train.answer_logits_only or cfg.train.digit_loss_weight != 1.0:
        trainer_cls = AnswerLossSFTTrainer
        if cfg.train.digit_loss_weight != 1.0:
            kwargs["token_weights"] = digit_token_weights(tok, cfg.train.digit_loss_weight)
    if cfg.train.group_batches:
        trainer_cls = with_mega_batches(trainer_cls, cfg.train.group_batches)
    args = sft_config(cfg, run, cfg.data.train_on_prompt)
    trainer = trainer_cls(model=model, args=args, train_dataset=train_ds, eval_dataset=eval_ds,
                          processing_class=tok, peft_config=peft_config(cfg.lora) if cfg.lora.enabled else None,
                          callbacks=[cb], **kwargs)
    if cfg.train.drop_padding_mask:
        drop_right_padding_mask(trainer.model)  # the PEFT wrapper when LoRA: its forward is what the trainer calls
    return trainer, cb, counts


# ------------------------------------------------------------------------------------------- run
def param_digest(model: torch.nn.Module) -> str:
    """sha256 of every trainable parameter's bytes (ranks of a DDP run must agree)."""
    h = hashlib.sha256()
    for name, p in sorted(model.named_parameters()):
        if p.requires_grad:
            h.update(name.encode())
            h.update(p.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()


def _rank_digests(model: torch.nn.Module, run: Run) -> list[str]:
    mine = param_digest(model)
    if run.world_size == 1:
        return [mine]
    out: list[Any] = [None] * run.world_size
    torch.distributed.all_gather_object(out, mine)
    return out


def save_final(trainer: Any, run: Run, cfg: Config, counts: dict) -> Path:
    """``RUN/model``: weights (or the adapter), tokenizer + chat template, generation config, model info
    (written into a staging folder, renamed into place when whole)."""
    final = run.dir / MODEL_DIR
    out = staged_dir(final)
    tok = trainer.processing_class
    model = trainer.model
    gen = getattr(model, "generation_config", None)
    if gen is not None:
        gen.eos_token_id, gen.pad_token_id, gen.do_sample = tok.eos_token_id, tok.pad_token_id, False
    trainer.save_model(str(out))
    tok.save_pretrained(str(out))
    write_json_atomic(out / MODEL_INFO, {
        "prompt_version": counts.get("prompt_version") or PROMPT_VERSION, "recipe": cfg.recipe,
        # what the model can read: its prompt layout and how many memories its training prompts showed
        "prompt_layout": counts.get("prompt_layout"), "k": counts.get("k"), "k_values": counts.get("k_values"),
        "k_zero_share": counts.get("k_zero_share"),
        "lora": cfg.lora.enabled, "base_model": cfg.model.path or None, "from_scratch": cfg.model.from_scratch,
        "dataset": cfg.data.dataset, "run_dir": str(run.dir)})
    return publish_dir(out, final)


def train(cfg: Config, run: Run, *, build: Any = None, save: Any = None) -> dict:
    """Train in ``run``; returns the summary also written to ``RUN/summary.json``. ``build``/``save`` replace
    :func:`build_trainer`/:func:`save_final` (the VLM recipe shares this loop)."""
    trainer, cb, counts = (build or build_trainer)(cfg, run)
    resume = run.resume_point()
    if resume is not None:
        state = json.loads((resume / "trainer_state.json").read_text())
        run.cut_metrics(int(state["global_step"]))
        log.info("resuming from %s (step %d)", resume, state["global_step"])
    t0 = time.perf_counter()
    result = trainer.train(resume_from_checkpoint=str(resume) if resume is not None else None)
    seconds = time.perf_counter() - t0
    digests = _rank_digests(trainer.model, run)
    finished = not cb.stopped_early
    summary = {"steps": trainer.state.global_step, "max_steps": trainer.state.max_steps, "finished": finished,
               "train_loss": float(result.training_loss), "seconds": round(seconds, 2),
               "world_size": run.world_size, "rank_param_digests": digests,
               "ranks_identical": len(set(digests)) == 1, "resumed_from": str(resume) if resume else None,
               "last": {k: v for k, v in (trainer.state.log_history[-1] if trainer.state.log_history else {}).items()},
               **counts}
    if run.is_main:
        summary["model_dir"] = str((save or save_final)(trainer, run, cfg, counts))
        write_json_atomic(run.dir / "summary.json", summary)
    if run.world_size > 1:
        torch.distributed.barrier()
    return summary


# ------------------------------------------------------------------------------------------- loading
def resolve_model_dir(ref: str | Path) -> Path:
    """The model folder of a run (``RUN/model``, else its latest checkpoint) or a model/export folder."""
    ref = Path(ref)
    if (ref / MODEL_DIR / "config.json").exists() or (ref / MODEL_DIR / "adapter_config.json").exists():
        return ref / MODEL_DIR
    if (ref / "config.json").exists() or (ref / "adapter_config.json").exists():
        return ref
    latest = ref / "checkpoints" / "latest.txt"
    if latest.exists():
        return ref / "checkpoints" / latest.read_text().strip()
    raise ConfigError(f"{ref}: not a fast_llm run folder or a model directory (no config.json, "
                      "adapter_config.json or checkpoints/latest.txt)")


def load_trained(ref: str | Path, device: str = "cpu", merge: bool = True) -> tuple[Any, Any, dict]:
    """(model in eval mode, tokenizer, model info) of a run or model folder; a LoRA adapter is loaded onto
    its base (``base_model_name_or_path``, a local path) and, with ``merge``, merged in memory."""

    path = resolve_model_dir(ref)
    info_file = path / MODEL_INFO
    info = json.loads(info_file.read_text()) if info_file.exists() else {}
    try:
        return _load(path, info, device, merge)
    except Exception as e:  # safetensors, JSON or shape errors: any of them means a broken folder
        raise ConfigError(f"{path}: the model does not load ({type(e).__name__}: {str(e)[:200]}); a save or copy "
                          "that did not finish? train again (the run resumes) or export it again") from None


def _load(path: Path, info: dict, device: str, merge: bool) -> tuple[Any, Any, dict]:
    from transformers import AutoModelForCausalLM, AutoTokenizer

    tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
    dtype = torch.float32 if device == "cpu" else "auto"  # CPU kernels are fastest (and exact) in float32
    if (path / "adapter_config.json").exists():
        from peft import AutoPeftModelForCausalLM

        model = AutoPeftModelForCausalLM.from_pretrained(path, local_files_only=True, dtype=dtype)
        if merge:
            model = model.merge_and_unload()
    else:
        model = AutoModelForCausalLM.from_pretrained(path, local_files_only=True, dtype=dtype)
    return model.to(device).eval(), tok, {**info, "path": str(path)}
