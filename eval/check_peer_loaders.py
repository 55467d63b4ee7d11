"""Load built instruction sets with LLaMA-Factory's and ms-swift's OWN dataset loaders; fail on any dropped row.

Run by ``eval/peer_loaders.sh check BUILD_DIR...`` inside each tool's throwaway venv (``--tool llamafactory``
or ``--tool swift``); this file imports nothing from the workbench, so it runs with the tool's own packages.
For each build folder it reads ``config.yaml`` (box format, pixel cap) and ``stats.json`` (the card's
``recommended_cutoff_len``), then

* **LLaMA-Factory** 0.9.5: ``get_train_args`` with the card's settings (``dataset_dir`` = the folder,
  ``dataset`` / ``eval_dataset`` = its ``dataset_info.json`` entries, the template of the box format,
  ``cutoff_len``, ``image_max_pixels``, ``crop_to_patches`` for InternVL), ``load_tokenizer`` and
  ``get_dataset(stage="sft")``: the aligner, the supervised preprocessor and the multimodal plugin that
  expands every ``<image>`` into the processor's image tokens.
* **ms-swift** 4.6: ``load_dataset`` on each ``{split}.jsonl`` (its row preprocessor deletes rows it
  rejects) and ``EncodePreprocessor`` with the template and ``max_length`` (rows over it are deleted).

A build passes when every row survives, every sample has at least one trained (label) token, and the image
tokens in each encoded sample are exactly what the builder measured (``image_tokens`` of the row; Qwen
families: pads + 2 markers per image, InternVL: 256 context tokens per tile + 2). The processors are tiny
(random BPE tokenizer, real image processors, no weights), built here with the tool's own transformers by
``--make-processors DIR`` (``qwen25vl/`` and ``internvl/``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from pathlib import Path

CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{ '<|im_start|>' + message['role'] + '\\n' }}"
    "{%- if message['content'] is string -%}{{ message['content'] }}{%- else -%}"
    "{%- for part in message['content'] -%}"
    "{%- if part['type'] == 'image' -%}{{ IMAGE }}{%- elif part['type'] == 'text' -%}{{ part['text'] }}{%- endif -%}"
    "{%- endfor -%}{%- endif -%}{{ '<|im_end|>\\n' }}"
    "{%- endfor -%}{%- if add_generation_prompt -%}{{ '<|im_start|>assistant\\n' }}{%- endif -%}"
)
# Qwen2's special tokens in id order from 151643: ms-swift's Qwen2-VL template hard-codes the image pad id
# 151655, so the tiny tokenizer puts them at Qwen's real ids (the vocabulary is filled up to there).
QWEN_SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
                "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>",
                "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>"]
QWEN_FIRST_SPECIAL_ID = 151643
INTERNVL_SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<img>", "</img>", "<IMG_CONTEXT>", "<video>"]
CORPUS = ("Summary: Ego is following the lane at 5.0 m/s. Critical objects: <ref>In CAM_FRONT, a car 12 m ahead "
          "in the ego lane</ref><box>[1, 2, 3, 4]</box>. Elaboration: Object 1: semantic spatial motion reasoning "
          "0123456789 What are objects to the back of the ego car? Frame (current) [[ ]] ( ) , . : ; - _ / ")


def _tokenizer(corpus: list[str], special: list[str], named: dict[str, str] | None = None,
               first_special_id: int | None = None):
    """A BPE tokenizer fitted to the builds' own text (8k vocabulary, digits split one by one as Qwen2 and
    InternVL2.5/3 tokenizers do), so sample lengths are close to a real tokenizer's on this data. With
    ``first_special_id`` the special tokens get consecutive ids from there (unused filler entries before)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    def fresh(model):
        tok = Tokenizer(model)
        tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Digits(individual_digits=True),
                                                     pre_tokenizers.ByteLevel(add_prefix_space=False)])
        tok.decoder = decoders.ByteLevel()
        return tok

    tok = fresh(models.BPE())
    tok.train_from_iterator([CORPUS] * 4 + corpus, trainers.BpeTrainer(
        vocab_size=8000, show_progress=False, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    if first_special_id is not None:
        state = json.loads(tok.to_str())["model"]
        vocab = dict(state["vocab"])
        vocab.update({f"<|unused_{i}|>": i for i in range(len(vocab), first_special_id)})
        merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in state["merges"]]
        tok = fresh(models.BPE(vocab=vocab, merges=merges))
    tok.add_special_tokens(special)
    # Named extra special tokens become attributes (tokenizer.start_image_token, ..._id), as InternVL's need.
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token=special[0],
                                   extra_special_tokens=named or special[1:])
    fast.add_tokens(["<ref>", "</ref>", "<box>", "</box>"], special_tokens=False)
    return fast


def build_corpus(builds: list[Path]) -> list[str]:
    texts = []
    for b in builds:
        for split in json.loads((b / "stats.json").read_text())["samples"]:
            for line in (b / f"{split}.jsonl").read_text().splitlines():
                texts += [m["content"] for m in json.loads(line)["messages"]]
    return texts


def make_processors(root: Path, builds: list[Path]) -> None:
    """Tiny Qwen2.5-VL and native InternVL processor folders (+ a config.json each, no weights)."""
    from transformers import (
        GotOcr2ImageProcessor,
        InternVLConfig,
        InternVLProcessor,
        InternVLVideoProcessor,
        Qwen2_5_VLConfig,
        Qwen2_5_VLProcessor,
        Qwen2VLImageProcessor,
        Qwen2VLVideoProcessor,
    )

    corpus = build_corpus(builds)
    q = root / "qwen25vl"
    tok = _tokenizer(corpus, QWEN_SPECIAL, first_special_id=QWEN_FIRST_SPECIAL_ID)
    assert tok.convert_tokens_to_ids("<|image_pad|>") == 151655
    size = {"shortest_edge": 56 * 56, "longest_edge": 448 * 448}
    proc = Qwen2_5_VLProcessor(image_processor=Qwen2VLImageProcessor(size=size), tokenizer=tok,
                               video_processor=Qwen2VLVideoProcessor(size=size),
                               chat_template=CHAT_TEMPLATE.replace("{{ IMAGE }}", "<|vision_start|><|image_pad|><|vision_end|>"))
    proc.save_pretrained(q)
    ids = {k: tok.convert_tokens_to_ids(t) for k, t in (("image_token_id", "<|image_pad|>"), ("video_token_id", "<|video_pad|>"),
                                                         ("vision_start_token_id", "<|vision_start|>"))}
    Qwen2_5_VLConfig(text_config={"vocab_size": len(tok), "hidden_size": 64, "num_hidden_layers": 1,
                                  "num_attention_heads": 4, "num_key_value_heads": 2}, **ids).save_pretrained(q)
    i = root / "internvl"
    tok = _tokenizer(corpus, INTERNVL_SPECIAL, {"start_image_token": "<img>", "end_image_token": "</img>",
                                           "context_image_token": "<IMG_CONTEXT>", "video_token": "<video>",
                                           "im_start": "<|im_start|>"})
    img = GotOcr2ImageProcessor(size={"height": 448, "width": 448}, crop_to_patches=False, max_patches=12)
    proc = InternVLProcessor(image_processor=img, tokenizer=tok, video_processor=InternVLVideoProcessor(),
                             image_seq_length=256, chat_template=CHAT_TEMPLATE.replace("{{ IMAGE }}", "<IMG_CONTEXT>"))
    proc.save_pretrained(i)
    InternVLConfig(text_config={"model_type": "qwen2", "vocab_size": len(tok), "hidden_size": 64,
                                "num_hidden_layers": 1, "num_attention_heads": 4, "num_key_value_heads": 2},
                   image_token_id=tok.convert_tokens_to_ids("<IMG_CONTEXT>")).save_pretrained(i)
    print(f"processors in {root}")


def build_facts(build: Path) -> dict:
    import yaml

    cfg = yaml.safe_load((build / "config.yaml").read_text())["instruct"]
    stats = json.loads((build / "stats.json").read_text())
    splits = list(stats["samples"])
    rows = {s: [json.loads(x) for x in (build / f"{s}.jsonl").read_text().splitlines()] for s in splits}
    return {"cfg": cfg, "stats": stats, "splits": splits, "rows": rows, "cutoff": stats["recommended_cutoff_len"],
            "family": "internvl" if cfg["box_format"] == "internvl" else "qwen"}


def _image_tokens_in(ids: list[int], tok, family: str) -> int:
    if family == "qwen":
        return ids.count(tok.convert_tokens_to_ids("<|image_pad|>")) + 2 * ids.count(tok.convert_tokens_to_ids("<|vision_start|>"))
    return ids.count(tok.convert_tokens_to_ids("<IMG_CONTEXT>")) + 2 * ids.count(tok.convert_tokens_to_ids("<img>"))


def _check_encoded(name: str, encoded: list[dict], rows: list[dict], tok, family: str) -> list[str]:
    errors = []
    if len(encoded) != len(rows):
        errors.append(f"{name}: {len(rows)} rows written, {len(encoded)} left after loading")
    for k, (enc, row) in enumerate(zip(encoded, rows)):
        n_img = _image_tokens_in(list(enc["input_ids"]), tok, family)
        if n_img != row["image_tokens"]:
            errors.append(f"{name}[{k}] {row['id']}: {n_img} image tokens encoded, {row['image_tokens']} measured")
        if not any(v != -100 for v in enc["labels"]):
            errors.append(f"{name}[{k}] {row['id']}: no trained token left")
    return errors


def check_llamafactory(build: Path, procs: Path) -> list[str]:
    from llamafactory.data import get_dataset, get_template_and_fix_tokenizer
    from llamafactory.hparams import get_train_args
    from llamafactory.model import load_tokenizer

    f = build_facts(build)
    info = json.loads((build / "dataset_info.json").read_text())
    names = {s: n for n, e in info.items() for s in f["splits"] if e["file_name"] == f"{s}.jsonl"}
    template = {"internvl": "intern_vl", "qwen2.5-vl": "qwen2_vl", "qwen2-vl": "qwen2_vl"}[f["cfg"]["box_format"]]
    args = {"model_name_or_path": str(procs / ("internvl" if f["family"] == "internvl" else "qwen25vl")),
            "stage": "sft", "do_train": True, "finetuning_type": "lora", "template": template,
            "dataset_dir": str(build), "dataset": ",".join(n for s, n in names.items() if s != "val"),
            "cutoff_len": f["cutoff"], "image_max_pixels": f["cfg"]["max_pixels"], "output_dir": tempfile.mkdtemp(),
            "report_to": "none", "overwrite_cache": True, "preprocessing_num_workers": 1}
    if "val" in names:
        args["eval_dataset"] = names["val"]
    if f["family"] == "internvl":
        args["crop_to_patches"] = True
    with open(Path(args["output_dir"]) / "llamafactory.log", "w") as log, contextlib.redirect_stdout(log):
        model_args, data_args, training_args, _, _ = get_train_args(args)
        tm = load_tokenizer(model_args)
        tpl = get_template_and_fix_tokenizer(tm["tokenizer"], data_args)
        dm = get_dataset(tpl, model_args, data_args, training_args, stage="sft", **tm)
    errors = _check_encoded("train", list(dm["train_dataset"]), [r for s in f["splits"] if s != "val"
                                                                for r in f["rows"][s]], tm["tokenizer"], f["family"])
    if "val" in names:
        errors += _check_encoded("val", list(dm["eval_dataset"]), f["rows"]["val"], tm["tokenizer"], f["family"])
    return errors


def check_swift(build: Path, procs: Path) -> list[str]:
    """ms-swift's own path: ``load_dataset`` (row preprocessor: deletes rows it rejects, e.g. a malformed
    ``objects`` column) then ``EncodePreprocessor`` with the card's template and ``max_length`` (the default
    ``truncation_strategy`` deletes rows over it). Relative image paths resolve against the current directory,
    so this runs from the build folder, as the card says."""
    import os

    from swift.dataset import EncodePreprocessor, load_dataset
    from swift.model import get_processor
    from swift.template import get_template

    f = build_facts(build)
    model_type, template_type = {"internvl": ("internvl", "internvl_hf"), "qwen2.5-vl": ("qwen2_5_vl", "qwen2_5_vl"),
                                 "qwen2-vl": ("qwen2_vl", "qwen2_vl")}[f["cfg"]["box_format"]]
    model_dir = str(procs / ("internvl" if f["family"] == "internvl" else "qwen25vl"))
    os.environ["MAX_PIXELS"] = str(f["cfg"]["max_pixels"])  # what --max_pixels sets
    proc = get_processor(model_dir, model_type=model_type, download_model=False)
    template = get_template(proc, max_length=f["cutoff"], template_type=template_type,
                            max_pixels=f["cfg"]["max_pixels"], truncation_strategy="delete")
    template.set_mode("train")
    tok = proc.tokenizer if hasattr(proc, "tokenizer") else proc
    errors: list[str] = []
    here = os.getcwd()
    os.chdir(build)
    try:
        for split in f["splits"]:
            loaded, _ = load_dataset([f"{split}.jsonl"], num_proc=1, load_from_cache_file=False)
            if len(loaded) != len(f["rows"][split]):
                errors.append(f"{split}: {len(f['rows'][split])} rows written, {len(loaded)} after load_dataset")
            encoded = EncodePreprocessor(template)(loaded, num_proc=1, load_from_cache_file=False)
            errors += _check_encoded(split, list(encoded), f["rows"][split], tok, f["family"])
    finally:
        os.chdir(here)
    return errors


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--make-processors", type=Path)
    p.add_argument("--tool", choices=["llamafactory", "swift"])
    p.add_argument("--processors", type=Path, default=Path("/tmp/peer-processors"))
    p.add_argument("builds", nargs="*", type=Path)
    a = p.parse_args(argv)
    if a.make_processors:
        make_processors(a.make_processors, [b.resolve() for b in a.builds])
        return 0
    check = check_llamafactory if a.tool == "llamafactory" else check_swift
    failed = 0
    for build in a.builds:
        errors = check(build.resolve(), a.processors)
        f = build_facts(build)
        n = sum(len(r) for r in f["rows"].values())
        print(f"{a.tool}: {build}: {'OK' if not errors else 'FAILED'} ({n} rows, {f['cfg']['mode']}, "
              f"{f['cfg']['box_format']}, cutoff {f['cutoff']})")
        for e in errors[:20]:
            print("   !", e)
        failed += bool(errors)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
