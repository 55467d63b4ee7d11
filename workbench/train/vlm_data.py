"""The VLM recipe's data side: model families, the instruct builder's rows as written, the image-token budget
and the collator that masks everything but the assistant turns.

* **Families**: the trainable ones of the registry (:func:`workbench.models.vlm.trainable_families`:
  Qwen2.5-VL, Qwen2-VL and native (``-hf``) InternVL), each with the box format its grounding text must be
  in, its transformers class, the module prefixes of its vision tower, projector and language model (LoRA
  goes into the language model only), and the extra tokens its processor wraps around each image's
  expansion (InternVL's ``<img>``/``</img>``); :func:`family` looks one up for a recipe.
* **Rows**: ``workbench.data.load_dataset_dir(DIR)`` -> ``InstructDataset.rows(split)``, used as written:
  each ``<image>`` placeholder becomes an image part (``workbench.builders.instruct_rows.to_hf_messages``) and
  the processor's own chat template renders it (the family's ``image_placeholder``, which the processor
  expands).
* **Budget** (:func:`sample_lengths`): the exact length of every sample after image expansion — the text as
  rendered, tokenized, plus each image's token count from the processor's own rule
  (``_get_num_multimodal_tokens`` with the recipe's pixel/tile settings; image headers read, never decoded).
  Samples over ``max_length`` are reported by file, line and id, and the run stops (a cut would make the model
  fail with "Image features and image tokens do not match", or teach a truncated answer).
* **Labels** (:func:`assistant_labels`): the loss covers each assistant turn's tokens and its end-of-turn token
  (``<|im_end|>``) and nothing else — system, user, template markers and every image token are -100. Found on
  token ids (the assistant header ``<|im_start|>assistant\\n`` to the next end-of-turn), so it works with
  each family's stock chat template, with or without ``{% generation %}`` markers.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch

from workbench.builders.instruct_rows import to_hf_messages
from workbench.data import InstructDataset, load_dataset_dir
from workbench.errors import ConfigError
from workbench.models.vlm import VLMFamily, get_family, trainable_families

IGNORE = -100


def family(name: str) -> VLMFamily:
    """The trainable family ``model.family`` names (ConfigError otherwise)."""
    if name not in trainable_families():
        raise ConfigError(f"model.family {name!r} is not one of {sorted(trainable_families())}")
    return get_family(name)


def model_class(fam: VLMFamily) -> Any:
    import transformers

    return getattr(transformers, fam.model_class)


# ------------------------------------------------------------------------------------------- dataset
def load_instruct(dataset_dir: str, fam: VLMFamily) -> Any:
    """The instruct dataset at ``dataset_dir``; its manifest's ``box_format`` must be the family's."""
    if not dataset_dir:
        raise ConfigError("data.dataset: name the instruct folder to train on (data.dataset=OUT of build instruct)")
    ds = load_dataset_dir(dataset_dir)
    manifest = Path(dataset_dir) / "manifest.json"
    if not isinstance(ds, InstructDataset):
        raise ConfigError(f"{manifest}: builder is {ds.builder!r}; the VLM recipe trains on `build instruct` output")
    got = ds.config.get("box_format")
    if got != fam.box_format:
        raise ConfigError(f"{manifest}: config.box_format is {got!r} but the recipe's model family needs "
                          f"{fam.box_format!r}; rebuild with `workbench build instruct ... box_format={fam.box_format}` "
                          "or pick the recipe of that family")
    return ds


def check_pixel_bounds(ds: Any, fam: VLMFamily, min_pixels: int, max_pixels: int) -> None:
    """Qwen2.5-VL grounds in absolute pixels of the image *as its processor resizes it*
    (``boxes_in_resized_pixels``): the dataset's boxes are right only when the recipe's pixel bounds are the
    ones it was built with."""
    if not fam.boxes_in_resized_pixels:
        return
    built = (ds.config.get("min_pixels"), ds.config.get("max_pixels"))
    if built != (min_pixels, max_pixels):
        raise ConfigError(f"{ds.root / 'manifest.json'}: built with min_pixels/max_pixels {built}, the recipe feeds "
                          f"({min_pixels}, {max_pixels}); Qwen2.5-VL boxes are absolute pixels of the resized image, "
                          "so they must match (set model.min_pixels / model.max_pixels, or rebuild)")


def split_rows(ds: Any, split: str, max_rows: int = 0) -> list[dict]:
    """Rows of ``split`` (images absolute), each tagged with ``_where`` = ``FILE:LINE`` for error messages."""
    rows = []
    file = ds.root / ds.manifest["splits"][split] if split in ds.manifest["splits"] else None
    for i, row in enumerate(ds.rows(split), start=1):
        row["_where"] = f"{file}:{i}"
        rows.append(row)
        if max_rows and len(rows) >= max_rows:
            break
    if not rows:
        raise ConfigError(f"{file}: no rows in split {split!r}")
    return rows


def hf_messages(row: dict) -> list[dict]:
    """The row's messages as chat-template input: image parts in place of ``<image>``; text-only messages keep
    a plain string content (every family's template takes that)."""
    out = []
    for m in to_hf_messages(row, "/"):
        if all(p["type"] == "text" for p in m["content"]):
            m = {"role": m["role"], "content": "".join(p["text"] for p in m["content"])}
        out.append(m)
    return out


def train_items(rows: list[dict]) -> list[dict]:
    """What the Trainer's dataset holds per row: id, where, messages (as written) and absolute image paths."""
    return [{"id": str(r["id"]), "where": r["_where"], "messages": json.dumps(r["messages"]), "images": r["images"]}
            for r in rows]


# ------------------------------------------------------------------------------------------- lengths
def image_size_hw(path: str) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:  # reads the header only
        return im.height, im.width


def image_token_counts(processor: Any, fam: VLMFamily, paths: list[str], proc_kwargs: dict) -> list[int]:
    """Tokens each image expands to in the model input (the processor's rule, wrap tokens included)."""
    if not paths:
        return []
    data = processor._get_num_multimodal_tokens(image_sizes=[image_size_hw(p) for p in paths], **proc_kwargs)
    return [int(n) + fam.image_wrap_tokens for n in data["num_image_tokens"]]


def render(processor: Any, messages: list[dict], generation: bool = False) -> str:
    return processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=generation)


def encode(processor: Any, rows: list[dict], proc_kwargs: dict, *, generation: bool = False,
           padding_side: str = "right") -> Any:
    """The model input of ``rows`` (instruct rows, images absolute): every processor call goes through here
    (the training collator, ``eval vlm``'s generation, the export smoke check), so all of them render the
    chat template and process the images alike, with the model's ``proc_kwargs`` (InternVL's tiling).
    ``generation``: the rows' messages end before the answer and the generation prompt is added."""
    from PIL import Image

    texts = [render(processor, hf_messages(r), generation) for r in rows]
    images = []
    for r in rows:
        for p in r["images"]:
            with Image.open(p) as im:
                images.append(im.convert("RGB"))
    return processor(text=texts, images=images or None, padding=True, padding_side=padding_side,
                     return_tensors="pt", **proc_kwargs)


def sample_lengths(rows: list[dict], processor: Any, fam: VLMFamily, proc_kwargs: dict) -> list[int]:
    """Exact input length of every row after image expansion (module docstring)."""
    tok = processor.tokenizer
    out = []
    for r in rows:
        text = render(processor, hf_messages(r))
        n_text = len(tok(text, add_special_tokens=False)["input_ids"])
        # one placeholder token per image in the rendered text is replaced by its expansion
        out.append(n_text + sum(n - 1 for n in image_token_counts(processor, fam, r["images"], proc_kwargs)))
    return out


def check_budget(rows: list[dict], lengths: list[int], max_length: int, what: str = "data.max_length") -> None:
    """Raise ConfigError listing every sample longer than ``max_length`` tokens (none is cut)."""
    over = [(r, n) for r, n in zip(rows, lengths, strict=True) if n > max_length]
    if not over:
        return
    lines = [f"  {r['_where']} id={r['id']}: {n} tokens ({n - max_length} over)" for r, n in over[:20]]
    more = f"\n  ... and {len(over) - 20} more" if len(over) > 20 else ""
    raise ConfigError(f"{len(over)} of {len(rows)} samples exceed {what}={max_length} tokens once images are "
                      f"expanded (longest {max(n for _, n in over)}); raise {what}, lower the pixel cap or rebuild "
                      "with a smaller cutoff_len:\n" + "\n".join(lines) + more)


# ------------------------------------------------------------------------------------------- labels
def assistant_labels(ids: list[int], header: list[int], end_id: int, ignore_ids: set[int]) -> tuple[list[int], int]:
    """(labels, assistant turns found): each turn's tokens after ``header`` up to and including ``end_id``;
    everything else, and any id in ``ignore_ids`` (image tokens), is IGNORE."""
    labels = [IGNORE] * len(ids)
    i, turns, h = 0, 0, len(header)
    while i <= len(ids) - h:
        if ids[i:i + h] != header:
            i += 1
            continue
        turns += 1
        j = i + h
        while j < len(ids):
            if ids[j] not in ignore_ids:
                labels[j] = ids[j]
            j += 1
            if ids[j - 1] == end_id:
                break
        i = j
    return labels, turns


class VLMCollator:
    """Rows -> a padded batch (``input_ids``, ``attention_mask``, ``labels``, ``pixel_values`` and the
    family's grid tensors). Images are decoded here; nothing is truncated. Keeps its own wall time."""

    def __init__(self, processor: Any, fam: VLMFamily, proc_kwargs: dict, turn_end: str | None = None,
                 assistant_header: str | None = None):
        tok = processor.tokenizer
        turn_end = turn_end or fam.turn_end  # the recipe may override the family's chat markers
        assistant_header = assistant_header or fam.assistant_header
        self.processor, self.fam, self.proc_kwargs = processor, fam, dict(proc_kwargs)
        self.end_id = tok.convert_tokens_to_ids(turn_end)
        if self.end_id is None or self.end_id == tok.unk_token_id:
            raise ConfigError(f"tokenizer {tok.name_or_path!r} has no end-of-turn token {turn_end!r}")
        self.header = tok(assistant_header, add_special_tokens=False)["input_ids"]
        self.pad_id = tok.pad_token_id if tok.pad_token_id is not None else self.end_id
        image_ids = [getattr(processor, "image_token_id", None), getattr(processor, "start_image_token_id", None),
                     getattr(processor, "end_image_token_id", None), getattr(processor, "video_token_id", None)]
        self.ignore_ids = {i for i in image_ids if i is not None}
        self.seconds = 0.0

    def __call__(self, examples: list[dict]) -> dict[str, torch.Tensor]:
        t0 = time.perf_counter()
        rows = [{**e, "messages": json.loads(e["messages"]) if isinstance(e["messages"], str) else e["messages"]}
                for e in examples]
        enc = encode(self.processor, rows, self.proc_kwargs)
        labels = []
        for r, ids, mask in zip(rows, enc["input_ids"].tolist(), enc["attention_mask"].tolist(), strict=True):
            lab, turns = assistant_labels(ids, self.header, self.end_id, self.ignore_ids)
            want = sum(m["role"] == "assistant" for m in r["messages"])
            if turns != want:
                raise ConfigError(f"{r.get('where', r['id'])}: the chat template rendered {turns} assistant headers "
                                  f"{self.header} for {want} assistant turns; the labels cannot be placed")
            labels.append([IGNORE if not m else x for x, m in zip(lab, mask, strict=True)])
        batch = dict(enc)
        batch["labels"] = torch.tensor(labels, dtype=torch.long)
        self.seconds += time.perf_counter() - t0
        return batch
