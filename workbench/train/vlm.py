"""Recipe ``vlm``: LoRA SFT of the slow system's VLM (Qwen2.5-VL, Qwen2-VL, native InternVL) on the instruct
builder's output, with the fast_llm recipe's machinery (TRL ``SFTTrainer``, PEFT, ``HarnessCallback``, exact
resume, metrics.jsonl + tensorboard, resolved config) in the harness's run folder.

``workbench train recipes/vlm_qwen25vl_7b_lora.yaml model.path=DIR data.dataset=OUT`` (multi-GPU:
``accelerate launch --config_file recipes/accelerate/ddp.yaml -m workbench.cli train ...`` or ``torchrun``).

Before any weights load: the dataset's ``box_format`` must be the family's, Qwen2.5-VL's pixel bounds must be
the ones the dataset was built with (its boxes are pixels of the resized image), and every sample must fit
``data.max_length`` after image expansion (over-long samples are listed and the run stops). Then the model
loads (``model.path``, local only, no remote code), the vision tower is frozen, LoRA goes into the language
model's linears only (the target regex names ``model.language_model``: PEFT's ``all-linear`` would also hit
the vision tower), the projector is trained (saved whole) with ``model.train_projector``. Labels: assistant
turns only (``workbench/train/vlm_data.py``).

Run folder: as fast_llm's (``workbench/train/llm.py``), with ``model/`` holding the adapter (or weights), the
processor (tokenizer, chat template, image processor with the recipe's pixel bounds), the generation config
and ``workbench_model.json`` (family, box format, processor settings).
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from workbench.errors import ConfigError
from workbench.fileio import publish_dir, staged_dir, write_json_atomic
from workbench.models.vlm import VLMFamily, family_of_model_type, trainable_families
from workbench.train import llm, vlm_data
from workbench.train.harness import Run, RunConfig
from workbench.train.llm import (
    DTYPES,
    MODEL_DIR,
    MODEL_INFO,
    HarnessCallback,
    LoraConfig,
    OptimConfig,
    TrainConfig,
)

log = logging.getLogger(__name__)

FamilyName = Literal["qwen2.5-vl", "qwen2-vl", "internvl"]


@dataclass
class VLMModelConfig:
    family: FamilyName = "qwen2.5-vl"
    path: str = ""  # local checkpoint directory (Qwen2.5-VL-7B-Instruct, ..., InternVL3-8B-hf); never fetched
    dtype: str = "bfloat16"  # weights as loaded: float32 | bfloat16 | float16
    attn_implementation: str = "sdpa"
    # Qwen2/2.5-VL image processor pixel bounds (0: the checkpoint's own); 448x448 = 200704
    min_pixels: int = 0
    max_pixels: int = 0
    # InternVL: one 448-px tile per image (false), or the processor's tiling into up to max_patches tiles
    crop_to_patches: bool = False
    max_patches: int = 12
    freeze_vision: bool = True  # the vision tower is never trained unless this is false (full fine-tuning only)
    train_projector: bool = False  # train the projector too (LoRA: saved whole through modules_to_save)
    # "" (default): the family's (workbench.models.vlm: "<|im_end|>" / "<|im_start|>assistant\n" for all three)
    turn_end: str = ""  # end-of-turn token: labelled after each answer, the eos of generation
    assistant_header: str = ""  # what the template puts before each assistant turn

    def validate(self) -> None:
        if self.dtype not in DTYPES:
            raise ConfigError(f"model.dtype {self.dtype!r} is not one of {sorted(DTYPES)}")
        if (self.min_pixels or self.max_pixels) and not 0 < self.min_pixels <= self.max_pixels:
            raise ConfigError("model.min_pixels / model.max_pixels: give both, 0 < min_pixels <= max_pixels")


@dataclass
class VLMDataConfig:
    dataset: str = ""  # a `workbench build instruct` output folder
    train_split: str = "train"
    eval_split: str = ""  # held-out loss at each epoch end ("" off)
    eval_max_examples: int = 64
    max_length: int = 4096  # tokens after image expansion; a longer sample stops the run before training
    max_examples: int = 0  # first N training rows (0: all)


@dataclass
class Config:
    recipe: str = "vlm"
    run: RunConfig = field(default_factory=lambda: RunConfig(output_dir="runs/vlm"))
    model: VLMModelConfig = field(default_factory=VLMModelConfig)
    lora: LoraConfig = field(default_factory=LoraConfig)
    data: VLMDataConfig = field(default_factory=VLMDataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> None:
        t = self.train
        if t.group_batches or t.digit_loss_weight != 1.0 or t.drop_padding_mask or t.answer_logits_only:
            raise ConfigError("train.group_batches, train.digit_loss_weight, train.drop_padding_mask and "
                              "train.answer_logits_only are the text LLM recipe's; the VLM recipe takes none of them "
                              "(untried there: its rope positions are computed from the mask)")


# ------------------------------------------------------------------------------------------- processor
def processor_kwargs(cfg: VLMModelConfig) -> dict:
    """Per-call image-processor settings, the family's (InternVL's processor turns tiling on unless told
    otherwise; Qwen's take none)."""
    return vlm_data.family(cfg.family).processor_kwargs(cfg.crop_to_patches, cfg.max_patches)


def turn_markers(cfg: VLMModelConfig) -> tuple[str, str]:
    """(end-of-turn token, assistant header): the recipe's, else the family's."""
    fam = vlm_data.family(cfg.family)
    return cfg.turn_end or fam.turn_end, cfg.assistant_header or fam.assistant_header


def load_processor(cfg: VLMModelConfig) -> Any:
    from transformers import AutoProcessor

    path = Path(cfg.path)
    if not (path / "config.json").exists():
        raise ConfigError(f"model.path {cfg.path!r}: not a local checkpoint directory with config.json "
                          "(nothing is downloaded; point it at the downloaded model)")
    proc = AutoProcessor.from_pretrained(path, local_files_only=True)
    fam = vlm_data.family(cfg.family)
    if fam.has_pixel_bounds and cfg.max_pixels:
        fam.set_pixel_bounds(proc, cfg.min_pixels, cfg.max_pixels)
    return proc


# ------------------------------------------------------------------------------------------- model
def load_model(cfg: VLMModelConfig, fam: VLMFamily) -> Any:
    mtype = json.loads((Path(cfg.path) / "config.json").read_text()).get("model_type")
    if mtype not in fam.model_types:
        raise ConfigError(f"{cfg.path}/config.json: model_type {mtype!r} is not a {cfg.family} checkpoint "
                          f"({fam.model_types}); set model.family or pick the family's recipe")
    return vlm_data.model_class(fam).from_pretrained(cfg.path, dtype=DTYPES[cfg.dtype], local_files_only=True,
                                                     attn_implementation=cfg.attn_implementation)


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def lora_target_regex(model: torch.nn.Module, fam: VLMFamily, targets: list[str]) -> str:
    """A PEFT ``target_modules`` regex naming only the language model's linears whose leaf name is in
    ``targets`` (``["all-linear"]``: every one of its linear leaves). The vision tower and the projector are
    never matched."""
    leaves = set()
    for name, mod in model.named_modules():
        if isinstance(mod, torch.nn.Linear) and _under(name, fam.language):
            leaf = name.rsplit(".", 1)[-1]
            if targets == ["all-linear"] or leaf in targets:
                leaves.add(leaf)
    if not leaves:
        raise ConfigError(f"lora.target_modules {targets}: no linear layer of that name under {fam.language}")
    return rf"^{re.escape(fam.language)}\..*\.({'|'.join(sorted(leaves))})$"


def prepare_model(model: Any, cfg: Config, fam: VLMFamily) -> Any:
    """Freeze the vision tower (and the projector unless trained); returns the PEFT config (or None)."""
    m = cfg.model
    names = [n for n, _ in model.named_parameters()]
    for prefix in (fam.vision, fam.projector, fam.language):  # a changed module layout must not go unnoticed
        if not any(_under(n, prefix) for n in names):
            raise ConfigError(f"{cfg.model.path}: no parameters under {prefix!r}; this transformers version lays "
                              f"out {fam.model_class} differently from what the recipe freezes and targets")
    for name, p in model.named_parameters():
        if (m.freeze_vision and _under(name, fam.vision) and not _under(name, fam.projector)) or (
                not m.train_projector and _under(name, fam.projector)):
            p.requires_grad_(False)
    if not cfg.lora.enabled:
        return None
    from peft import LoraConfig as PeftLora

    keep = [fam.projector.rsplit(".", 1)[-1]] if m.train_projector else None
    return PeftLora(r=cfg.lora.r, lora_alpha=cfg.lora.alpha, lora_dropout=cfg.lora.dropout, bias="none",
                    target_modules=lora_target_regex(model, fam, list(cfg.lora.target_modules)),
                    modules_to_save=keep, task_type="CAUSAL_LM")


# ------------------------------------------------------------------------------------------- trainer
def prepare_data(cfg: Config) -> tuple[Any, Any, dict, list[dict], list[dict] | None]:
    """(processor, family, counts, train rows, eval rows): every check that needs no weights."""
    fam = vlm_data.family(cfg.model.family)
    d = cfg.data
    ds = vlm_data.load_instruct(d.dataset, fam)
    proc = load_processor(cfg.model)
    kw = processor_kwargs(cfg.model)
    if fam.boxes_in_resized_pixels:  # the boxes are pixels of the resize with the build's bounds
        vlm_data.check_pixel_bounds(ds, fam, *fam.pixel_bounds(proc))
    rows = vlm_data.split_rows(ds, d.train_split, d.max_examples)
    lengths = vlm_data.sample_lengths(rows, proc, fam, kw)
    vlm_data.check_budget(rows, lengths, d.max_length)
    counts = {"train_examples": len(rows), "tokens_mean": round(sum(lengths) / len(lengths), 1),
              "tokens_max": max(lengths), "images": sum(len(r["images"]) for r in rows)}
    erows = None
    if d.eval_split:
        erows = vlm_data.split_rows(ds, d.eval_split, d.eval_max_examples)
        vlm_data.check_budget(erows, vlm_data.sample_lengths(erows, proc, fam, kw), d.max_length)
        counts["eval_examples"] = len(erows)
    return proc, fam, counts, rows, erows


def build_trainer(cfg: Config, run: Run) -> tuple[Any, HarnessCallback, dict]:
    """(SFTTrainer, its harness callback, data counts) for ``cfg`` in ``run``."""
    from trl import SFTTrainer

    import datasets

    proc, fam, counts, rows, erows = prepare_data(cfg)
    model = load_model(cfg.model, fam)
    peft_cfg = prepare_model(model, cfg, fam)
    if cfg.train.gradient_checkpointing:
        model.enable_input_require_grads()  # LoRA + checkpointing: the frozen embeddings' output must need grad
    args = llm.sft_config(cfg, run)
    args.remove_unused_columns = False  # the collator needs messages, images and ids as written
    args.dataset_kwargs = {"skip_prepare_dataset": True}
    collator = vlm_data.VLMCollator(proc, fam, processor_kwargs(cfg.model), *turn_markers(cfg.model))
    cb = HarnessCallback(run, cfg.run.max_steps)
    trainer = SFTTrainer(model=model, args=args, train_dataset=datasets.Dataset.from_list(vlm_data.train_items(rows)),
                         eval_dataset=datasets.Dataset.from_list(vlm_data.train_items(erows)) if erows else None,
                         processing_class=proc, data_collator=collator, peft_config=peft_cfg, callbacks=[cb])
    counts["trainable_params"] = sum(p.numel() for p in trainer.model.parameters() if p.requires_grad)
    return trainer, cb, counts


def save_final(trainer: Any, run: Run, cfg: Config, counts: dict) -> Path:
    """``RUN/model``: adapter (or weights), processor + chat template, generation config, model info (staged and
    renamed into place when whole, as the LLM recipe's)."""
    final = run.dir / MODEL_DIR
    out = staged_dir(final)
    proc = trainer.processing_class
    tok = proc.tokenizer
    turn_end = turn_markers(cfg.model)[0]
    gen = getattr(trainer.model, "generation_config", None)
    if gen is not None:
        gen.eos_token_id = tok.convert_tokens_to_ids(turn_end)
        gen.pad_token_id, gen.do_sample = tok.pad_token_id, False
    trainer.save_model(str(out))
    proc.save_pretrained(str(out))
    if gen is not None:
        gen.save_pretrained(str(out))
    fam = vlm_data.family(cfg.model.family)
    info = {"recipe": cfg.recipe, "family": cfg.model.family, "box_format": fam.box_format,
            "model_class": fam.model_class, "lora": cfg.lora.enabled, "base_model": cfg.model.path,
            "dataset": cfg.data.dataset, "run_dir": str(run.dir), "processor_kwargs": processor_kwargs(cfg.model),
            "turn_end": turn_end, "train_projector": cfg.model.train_projector}
    if fam.has_pixel_bounds:
        info["min_pixels"], info["max_pixels"] = fam.pixel_bounds(proc)
    write_json_atomic(out / MODEL_INFO, info)
    return publish_dir(out, final)


def train(cfg: Config, run: Run) -> dict:
    """Train in ``run`` (the fast_llm loop: resume, early stop, digests, summary.json)."""
    return llm.train(cfg, run, build=build_trainer, save=save_final)


# ------------------------------------------------------------------------------------------- loading
EXPORT_INFO = "workbench_export.json"  # written by ``workbench export model`` (workbench/export/model.py)


def _family_of_checkpoint(path: Path) -> str:
    """The family of a folder without workbench info, from its ``config.json`` (an adapter's: its base's)."""
    cfg = path / "config.json"
    if not cfg.exists() and (path / "adapter_config.json").exists():
        cfg = Path(json.loads((path / "adapter_config.json").read_text()).get("base_model_name_or_path") or "")
        cfg = cfg / "config.json"
    mtype = json.loads(cfg.read_text()).get("model_type") if cfg.is_file() else None
    fam = family_of_model_type(mtype)
    if fam is None or not fam.model_class:
        raise ConfigError(f"{path}: no {MODEL_INFO} / {EXPORT_INFO}, and config.json model_type {mtype!r} is none "
                          f"of the VLM families {sorted(trainable_families())}")
    return fam.name


def model_info(ref: str | Path) -> tuple[Path, dict]:
    """(model folder, info) of a ``vlm`` run, its ``model/``, an export or a plain checkpoint of a family, read
    without loading weights. ``info``: ``family``, ``box_format``, ``processor_kwargs`` (what every processor
    call must pass: training's, generation's, the export smoke check's) and, for Qwen, the trained
    ``min_pixels``/``max_pixels`` (absent for a checkpoint the workbench did not train: its processor's own)."""
    path = llm.resolve_model_dir(ref)
    info: dict = {}
    for name in (MODEL_INFO, EXPORT_INFO):
        if (path / name).exists():
            info = {**json.loads((path / name).read_text()), **info}
    info.setdefault("family", _family_of_checkpoint(path))
    fam = vlm_data.family(info["family"])
    info.setdefault("box_format", fam.box_format)
    info.setdefault("processor_kwargs", {})
    return path, {**info, "path": str(path)}


def load_trained(ref: str | Path, device: str = "cpu", merge: bool = True, dtype: Any = None) -> tuple[Any, Any, dict]:
    """(model in eval mode, processor, :func:`model_info`) of a run, model, export or checkpoint folder: the one
    loader of training's output (``eval vlm``, ``export model``). A LoRA adapter is loaded onto its base
    (``base_model_name_or_path``, a local path) and, with ``merge``, merged in memory; the processor is the
    folder's (the one trained with), else the adapter's base's."""
    from transformers import AutoProcessor

    path, info = model_info(ref)
    cls = vlm_data.model_class(vlm_data.family(info["family"]))
    if dtype is None:  # CPU kernels are fastest (and exact) in float32; "auto" keeps the saved dtype
        dtype = torch.float32 if device == "cpu" else "auto"
    proc_dir = path
    adapter = path / "adapter_config.json"
    if adapter.exists():
        from peft import PeftModel

        base = json.loads(adapter.read_text()).get("base_model_name_or_path")
        if not base or not Path(base).is_dir():
            raise ConfigError(f"{adapter}: base_model_name_or_path {base!r} is not a local folder (nothing is "
                              "downloaded); export a merged model or fix the path")
        model = PeftModel.from_pretrained(cls.from_pretrained(base, local_files_only=True, dtype=dtype), path)
        if merge:
            model = model.merge_and_unload()
        if not any((path / f).exists() for f in ("preprocessor_config.json", "processor_config.json")):
            proc_dir = Path(base)
    else:
        model = cls.from_pretrained(path, local_files_only=True, dtype=dtype)
    proc = AutoProcessor.from_pretrained(proc_dir, local_files_only=True)
    return model.to(device).eval(), proc, info
