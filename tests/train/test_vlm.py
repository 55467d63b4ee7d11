"""The VLM recipe on each family's tiny model and a tiny built instruct dataset: labels cover exactly the
assistant turns (prompt and image tokens masked, on token ids), the budget check is exact, a real recipe runs
through the CLI (loss falls on an overfit set, resume continues the same curve), LoRA stays out of the vision
tower, and the checks that must come before any weights load do."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from workbench.cli import main
from workbench.config import load_yaml
from workbench.errors import ConfigError
from workbench.testing.tiny_vlm import BOX_FORMAT, ON_CPU, RECIPE, build_tiny_vlm, make_tiny_instruct
from workbench.train.harness import load_recipe_config, read_metrics

REPO = Path(__file__).resolve().parents[2]
RECIPES = REPO / "recipes"
FAMILIES = ["qwen2.5-vl", "qwen2-vl", "internvl"]
# Overfit: 4 training samples, batch 2, 3 epochs = 6 steps at a high constant-ish rate.
FAST = ["optim.lr=0.02", "optim.global_batch_size=2", "optim.per_device_batch_size=2", "optim.epochs=3",
        "optim.warmup_steps=0", "run.log_every_steps=1", "run.checkpoint_every_steps=2", "lora.r=8", "lora.alpha=16"]
# Per family, one more recipe option exercised: Qwen2.5-VL with a held-out loss each epoch; InternVL's vision attention also has q_proj (all-linear must
# still miss it) with the projector trained; Qwen2-VL with gradient checkpointing (LoRA needs input grads).
EXTRA = {"qwen2.5-vl": ["data.eval_split=val"], "qwen2-vl": ["train.gradient_checkpointing=true"],
         "internvl": ["lora.target_modules=[all-linear]", "model.train_projector=true"]}


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> dict[str, tuple[Path, Path]]:
    """family -> (tiny model folder, tiny instruct dataset in its box format)."""
    root = tmp_path_factory.mktemp("vlm")
    return {f: (build_tiny_vlm(f, root / f"model_{f}"), make_tiny_instruct(root / f, BOX_FORMAT[f])) for f in FAMILIES}


def _cfg(family: str, assets, out: Path, extra: list[str] = ()):
    model, data = assets[family]
    return load_recipe_config(RECIPES / RECIPE[family], [f"model.path={model}", f"data.dataset={data}",
                                                         f"run.output_dir={out}", *ON_CPU, *extra])[1]


@pytest.mark.parametrize("family", FAMILIES)
def test_labels_cover_exactly_the_answer_and_budget_is_exact(family, assets, tmp_path):
    from workbench.train import vlm, vlm_data

    cfg = _cfg(family, assets, tmp_path / "run")
    proc, fam, counts, rows, _ = vlm.prepare_data(cfg)
    kw = vlm.processor_kwargs(cfg.model)
    collate = vlm_data.VLMCollator(proc, fam, kw)
    batch = collate(vlm_data.train_items(rows[:2]))
    tok = proc.tokenizer
    end = tok.convert_tokens_to_ids("<|im_end|>")
    lengths = vlm_data.sample_lengths(rows[:2], proc, fam, kw)
    for k, row in enumerate(rows[:2]):
        ids, labels = batch["input_ids"][k].tolist(), batch["labels"][k].tolist()
        n = int(batch["attention_mask"][k].sum())
        assert n == lengths[k]  # the budget check counts exactly what the model is fed
        answer = tok(row["messages"][-1]["content"], add_special_tokens=False)["input_ids"] + [end]
        assert [x for x in labels if x != -100] == answer
        start = next(i for i, x in enumerate(labels) if x != -100)
        assert labels[start:start + len(answer)] == answer == ids[start:start + len(answer)]
        assert set(labels[:start]) == {-100} and set(labels[start + len(answer):]) <= {-100}
        img_ids = {proc.image_token_id}
        n_img = sum(x in img_ids for x in ids)
        per_image = vlm_data.image_token_counts(proc, fam, row["images"], kw)
        assert n_img == sum(per_image) - fam.image_wrap_tokens * len(per_image) > 0
        assert all(x == -100 for x, i in zip(labels, ids, strict=True) if i in img_ids)
    assert counts["train_examples"] == 4 and counts["tokens_max"] >= max(lengths)


@pytest.mark.parametrize("family", FAMILIES)
def test_labels_multi_turn_multi_image(family, assets, tmp_path):
    """A DriveLM-style dialogue with two images: every assistant turn is labelled, nothing else."""
    from workbench.train import vlm, vlm_data

    cfg = _cfg(family, assets, tmp_path / "run")
    proc, fam, _, rows, _ = vlm.prepare_data(cfg)
    kw = vlm.processor_kwargs(cfg.model)
    img = rows[0]["images"][0]
    answers = ["<ref>In CAM_FRONT, a car</ref><box>[1, 2, 3, 4]</box> ahead.", "Brake gently to a stop."]
    row = {"id": "dialogue", "_where": "crafted", "images": [img, img], "messages": [
        {"role": "system", "content": "Drive."}, {"role": "user", "content": "<image>\n<image>\nWhat is ahead?"},
        {"role": "assistant", "content": answers[0]}, {"role": "user", "content": "What should ego do?"},
        {"role": "assistant", "content": answers[1]}]}
    batch = vlm_data.VLMCollator(proc, fam, kw)(vlm_data.train_items([row, rows[1]]))
    tok = proc.tokenizer
    end = tok.convert_tokens_to_ids("<|im_end|>")
    want = [i for a in answers for i in tok(a, add_special_tokens=False)["input_ids"] + [end]]
    assert [x for x in batch["labels"][0].tolist() if x != -100] == want
    assert int(batch["attention_mask"][0].sum()) == vlm_data.sample_lengths([row], proc, fam, kw)[0]
    n_img = int((batch["input_ids"][0] == proc.image_token_id).sum())
    assert n_img == 2 * (vlm_data.image_token_counts(proc, fam, [img], kw)[0] - fam.image_wrap_tokens)
    # the shorter (crafted) row is padded on the right, and padding is never labelled
    pad = batch["attention_mask"] == 0
    assert bool(pad[0].any()) and not bool(pad[0, 0]) and bool((batch["labels"][pad] == -100).all())


@pytest.mark.parametrize("family", FAMILIES)
def test_recipe_trains_resumes_and_exports(family, assets, tmp_path):
    from safetensors import safe_open

    model_dir, data = assets[family]
    common = ["train", str(RECIPES / RECIPE[family]), f"model.path={model_dir}", f"data.dataset={data}", *ON_CPU,
              *FAST, *EXTRA[family]]
    full, part = tmp_path / "full", tmp_path / "part"
    assert main([*common, f"run.output_dir={full}"]) == 0
    losses = [m["loss"] for m in read_metrics(full) if "loss" in m]
    assert len(losses) == 6 and losses[-1] < 0.85 * losses[0], losses  # it learns the overfit set
    assert main([*common, f"run.output_dir={part}", "run.max_steps=3"]) == 0
    assert json.loads((part / "summary.json").read_text())["finished"] is False
    assert main([*common, f"run.output_dir={part}"]) == 0
    resumed = [m["loss"] for m in read_metrics(part) if "loss" in m]
    assert [m["step"] for m in read_metrics(part) if "loss" in m] == [1, 2, 3, 4, 5, 6]
    assert resumed == pytest.approx(losses, abs=1e-4)
    assert json.loads((part / "summary.json").read_text())["resumed_from"].endswith("checkpoint-3")

    # run folder: adapter restricted to the language model; processor, model info, resolved config
    adapter = json.loads((full / "model" / "adapter_config.json").read_text())
    assert adapter["target_modules"].startswith(r"^model\.language_model\.")
    with safe_open(full / "model" / "adapter_model.safetensors", "pt") as fh:
        keys = list(fh.keys())
    lora = [k for k in keys if "lora_" in k]
    assert lora and all(".language_model." in k for k in lora)
    assert not [k for k in lora if "visual" in k or "vision_tower" in k or "projector" in k]
    if family == "internvl":  # all-linear still missed the vision tower's q_proj; the projector was trained
        assert {k.rsplit(".", 3)[-3] for k in lora} >= {"q_proj", "down_proj"}
        assert any("multi_modal_projector" in k for k in keys)
    info = json.loads((full / "model" / "workbench_model.json").read_text())
    assert info["family"] == family and info["box_format"] == BOX_FORMAT[family]
    assert load_yaml(full / "config.yaml")["model"]["family"] == family
    _, saved = load_recipe_config(full / "config.yaml")
    assert saved.optim.epochs == 3 and saved.recipe == "vlm"

    # export --merge: safetensors without LoRA keys, processor + template, generation config, box format
    out = tmp_path / "export"
    assert main(["export", "model", str(full), "--merge", "--out", str(out), "--smoke-data", f"{data}:val"]) == 0
    exp = json.loads((out / "workbench_export.json").read_text())
    assert exp["merged"] and exp["box_format"] == BOX_FORMAT[family] and exp["family"] == family
    assert exp["smoke"]["generated_tokens"] > 0 and exp["smoke"]["max_logit_diff"] < 1e-4
    assert exp["smoke"]["image_tokens"] > 0
    with safe_open(out / "model.safetensors", "pt") as fh:
        assert not [k for k in fh.keys() if "lora" in k]
    _reload_and_generate(family, out, data)
    _eval_run_and_export(family, full, out, data, tmp_path)
    if family == "qwen2.5-vl":
        assert [m["step"] for m in read_metrics(full) if "eval_loss" in m] == [2, 4, 6]
        adapter_out = tmp_path / "adapter"  # without --merge: the adapter + processor, loading onto its base
        assert main(["export", "model", str(full), "--out", str(adapter_out)]) == 0
        exp = json.loads((adapter_out / "workbench_export.json").read_text())
        assert exp["adapter_only"] and not (adapter_out / "model.safetensors").exists()
        assert exp["smoke"]["max_logit_diff"] < 1e-4 and exp["smoke"]["prompt_id"] == "smoke"


RESULT_KEYS = {"n": int, "precision": float, "recall": float, "f1": float, "rouge_l": float, "unparseable_rate": float}


def _eval_run_and_export(family: str, run: Path, export: Path, data: Path, tmp_path: Path) -> None:
    """``eval vlm`` on the run folder and on its merged export: the results.json schema, the processor settings
    and resize bounds the model was trained with, exactly the image tokens training fed, the same answers."""
    from workbench.testing.tiny_vlm import TINY_MAX_PIXELS, TINY_MIN_PIXELS
    from workbench.train import vlm, vlm_data

    results, answers = {}, {}
    for name, model in (("run", run), ("export", export)):
        out = tmp_path / f"eval_{name}"
        assert main(["eval", "vlm", "--model", str(model), "--data", f"{data}:val", "--out", str(out),
                     "max_examples=2", "batch_size=2", "max_new_tokens=6", "threads=1"]) == 0
        r = results[name] = json.loads((out / "results.json").read_text())
        answers[name] = [json.loads(x)["prediction"] for x in (out / "predictions.jsonl").open()]
        assert all(isinstance(r[k], t) for k, t in RESULT_KEYS.items()) and r["n"] == 2, r
        assert r["per_camera"] and all(isinstance(v[k], float) for v in r["per_camera"].values()
                                       for k in ("precision", "recall", "f1"))
        assert r["family"] == family and r["box_format"] == BOX_FORMAT[family] and r["latency_s_per_sample"] > 0
        assert (out / "report.md").exists()
    assert results["run"]["model"] == str(run / "model") and results["export"]["model"] == str(export)
    _, proc, info = vlm.load_trained(run)
    assert info["processor_kwargs"] == ({"crop_to_patches": False, "max_patches": 12} if family == "internvl" else {})
    for r in results.values():
        assert r["processor_kwargs"] == info["processor_kwargs"]
        assert r["processor_pixels"] == (None if family == "internvl" else [TINY_MIN_PIXELS, TINY_MAX_PIXELS])
    # the image tokens generation fed are the ones training counts (InternVL: one tile, not the processor's tiling)
    fam = vlm_data.family(family)
    rows = vlm_data.split_rows(vlm_data.load_instruct(str(data), fam), "val", 2)
    trained = sum(n - fam.image_wrap_tokens for r in rows
                  for n in vlm_data.image_token_counts(proc, fam, r["images"], info["processor_kwargs"]))
    assert results["run"]["image_tokens_per_item"] == results["export"]["image_tokens_per_item"] == trained / 2
    if family == "internvl":
        tiled = sum(n - fam.image_wrap_tokens for r in rows for n in vlm_data.image_token_counts(
            proc, fam, r["images"], {}))
        assert tiled > trained  # what the processor's defaults (tiling) would have fed
    assert answers["run"] == answers["export"]  # the merged export answers as the run does (greedy)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["qwen2-vl", "internvl"])
def test_overfit_model_answers_with_parseable_grounded_boxes(family, assets, tmp_path):
    """50 steps on one sample, then ``eval vlm`` on it: the tiny model writes that sample's refs and boxes. For
    InternVL this needs generation to feed the image as training did (one tile, not the processor's tiling):
    with the processor's defaults the same run answers garbage."""
    model_dir, data = assets[family]
    run, out = tmp_path / "run", tmp_path / "eval"
    assert main(["train", str(RECIPES / RECIPE[family]), f"model.path={model_dir}", f"data.dataset={data}", *ON_CPU,
                 f"run.output_dir={run}", "data.max_examples=1", "optim.global_batch_size=1",
                 "optim.per_device_batch_size=1", "optim.epochs=50", "optim.warmup_steps=0", "optim.schedule=constant",
                 "optim.lr=0.01", "run.checkpoint_every_steps=1000", "run.log_every_steps=10"]) == 0
    assert main(["eval", "vlm", "--model", str(run), "--data", f"{data}:train", "--out", str(out), "max_examples=1",
                 "max_new_tokens=400", "threads=1"]) == 0
    r = json.loads((out / "results.json").read_text())
    assert r["unparseable_rate"] == 0.0 and r["objects"]["reference"] > 0, r
    assert (r["precision"], r["recall"], r["f1"]) == (1.0, 1.0, 1.0) and r["rouge_l"] > 0.5


def _reload_and_generate(family: str, out: Path, data: Path) -> None:
    """The merged folder through plain from_pretrained: the family's class + AutoProcessor, one image."""
    import torch
    from PIL import Image
    from transformers import AutoProcessor, GenerationConfig

    from workbench.data import load_dataset_dir
    from workbench.train import vlm_data

    model = vlm_data.model_class(vlm_data.family(family)).from_pretrained(out).eval()
    proc = AutoProcessor.from_pretrained(out)
    assert proc.chat_template and "<|im_start|>" in proc.chat_template
    gen = GenerationConfig.from_pretrained(out)
    assert gen.do_sample is False and gen.eos_token_id == proc.tokenizer.convert_tokens_to_ids("<|im_end|>")
    row = next(load_dataset_dir(data).rows("val"))
    msgs = vlm_data.hf_messages({**row, "messages": row["messages"][:-1]})
    text = proc.apply_chat_template(msgs, tokenize=False, add_generation_prompt=True)
    kw = {"crop_to_patches": False} if family == "internvl" else {}
    enc = proc(text=[text], images=[Image.open(p).convert("RGB") for p in row["images"]], return_tensors="pt", **kw)
    with torch.inference_mode():
        gen.max_new_tokens = 8
        ids = model.generate(**enc, generation_config=gen)
    assert ids.shape[1] > enc["input_ids"].shape[1]


def test_checks_before_any_weights_load(assets, tmp_path):
    # a model folder whose weights would not load: every check below must fire before they are read
    broken = tmp_path / "broken"
    shutil.copytree(assets["qwen2.5-vl"][0], broken)
    (broken / "model.safetensors").write_bytes(b"not safetensors")
    qwen25_data, qwen2_data = assets["qwen2.5-vl"][1], assets["qwen2-vl"][1]
    base = ["train", str(RECIPES / RECIPE["qwen2.5-vl"]), f"model.path={broken}", *ON_CPU]

    from workbench.train import vlm
    from workbench.train.harness import Run

    def build(extra):
        out = tmp_path / f"r{len(list(tmp_path.glob('r*')))}"
        cfg = load_recipe_config(RECIPES / RECIPE["qwen2.5-vl"], [f"model.path={broken}", *ON_CPU,
                                                                  f"run.output_dir={out}", *extra])[1]
        return vlm.build_trainer(cfg, Run.open(cfg))

    with pytest.raises(ConfigError, match=r"box_format is 'qwen2-vl' but .* needs 'qwen2.5-vl'"):
        build([f"data.dataset={qwen2_data}"])
    with pytest.raises(ConfigError, match=r"min_pixels/max_pixels \(3136, 12544\).*\(3136, 200704\)"):
        build([f"data.dataset={qwen25_data}", "model.max_pixels=200704"])
    with pytest.raises(ConfigError, match=r"4 of 4 samples exceed data.max_length=100") as e:
        build([f"data.dataset={qwen25_data}", "data.max_length=100"])
    assert f"{qwen25_data / 'train.jsonl'}:1 id=ep000/000000" in str(e.value)
    for text_only in ("train.group_batches=2", "train.digit_loss_weight=0.5", "train.drop_padding_mask=true",
                      "train.answer_logits_only=true"):
        with pytest.raises(ConfigError, match="the text LLM recipe's; the VLM recipe takes none"):
            build([f"data.dataset={qwen25_data}", "train.sampling=group_by_length", text_only])
    with pytest.raises(Exception, match="safetensors|header|deserializ|load"):  # past the checks: weights load
        build([f"data.dataset={qwen25_data}"])
    # the CLI reports the over-long samples and exits 2 with nothing trained
    assert main([*base, f"data.dataset={qwen25_data}", "data.max_length=100", f"run.output_dir={tmp_path / 'c'}"]) == 2
    assert not (tmp_path / "c" / "checkpoints").exists()
    # a checkpoint of another family is refused by its config, before the weights
    with pytest.raises(ConfigError, match="model_type 'qwen2_5_vl' is not a qwen2-vl checkpoint"):
        cfg = load_recipe_config(RECIPES / RECIPE["qwen2-vl"], [f"model.path={broken}", f"data.dataset={qwen2_data}",
                                                                f"run.output_dir={tmp_path / 'q'}", *ON_CPU])[1]
        vlm.build_trainer(cfg, Run.open(cfg))


def test_every_vlm_recipe_loads_with_the_papers_settings():
    paper = {"qwen2.5-vl": (0.9, 0.95, 1e-5), "qwen2-vl": (0.9, 0.95, 1e-5), "internvl": (0.9, 0.99, 4e-5)}
    for family, name in RECIPE.items():
        text = (RECIPES / name).read_text()
        assert text.startswith(f"# workbench train recipes/{name} ") and "accelerate launch" in text[:600]
        mod, cfg = load_recipe_config(RECIPES / name, ["model.path=/models/x"])
        assert mod.__name__ == "workbench.train.vlm" and cfg.model.family == family
        o = cfg.optim
        assert (o.adam_beta1, o.adam_beta2, o.lr) == paper[family]
        assert (o.global_batch_size, o.epochs, o.schedule) == (8, 5, "cosine")
        assert cfg.train.bf16 and cfg.train.gradient_checkpointing and cfg.lora.enabled
        assert cfg.model.freeze_vision and not cfg.model.train_projector and cfg.model.dtype == "bfloat16"
        if family == "internvl":
            assert cfg.model.crop_to_patches is False  # one 448-px tile per image
        else:
            assert (cfg.model.min_pixels, cfg.model.max_pixels) == (56 * 56, 448 * 448)
    with pytest.raises(ConfigError, match="family"):
        load_recipe_config(RECIPES / RECIPE["internvl"], ["model.family=llava"])


@pytest.mark.slow
def test_two_process_gloo_run_ends_with_identical_weights(assets, tmp_path):
    import os
    import subprocess
    import sys

    model_dir, data = assets["qwen2.5-vl"]
    out = tmp_path / "ddp"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29541",
           "-m", "workbench.cli", "train", str(RECIPES / RECIPE["qwen2.5-vl"]), f"model.path={model_dir}",
           f"data.dataset={data}", f"run.output_dir={out}", *ON_CPU, "optim.per_device_batch_size=1",
           "optim.global_batch_size=2", "optim.epochs=1"]
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 2  # 4 samples / global batch 2
    assert summary["ranks_identical"] is True and len(summary["rank_param_digests"]) == 2
