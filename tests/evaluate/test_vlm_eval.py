"""workbench eval vlm on small built instruction sets: the reference answers score 1, shifted boxes 0, garbled
text is counted unparseable, bad prediction files are named, and a tiny random Qwen2.5-VL runs through the CLI."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from workbench.builders.boxes import format_box, parse_box_text
from workbench.builders.instruct import InstructConfig, build_instruct
from workbench.cli import main
from workbench.config import load_config
from workbench.data import load_dataset_dir
from workbench.errors import LogError
from workbench.evaluate.grounding import REF_BOX_RE
from workbench.evaluate.vlm import VLMEvalConfig, eval_items, evaluate_vlm, load_predictions, strip_boxes
from workbench.logs.spec import adhoc_spec
from workbench.testing.camera_logs import make_synthetic_log

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
SPLIT = ["split.mode=lists", "split.train=[ep000]", "split.val=[ep001]"]


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory) -> Path:
    return make_synthetic_log(tmp_path_factory.mktemp("vlmlog"), n_episodes=2, n_frames=6)


def _build(log_dir: Path, out: Path, *overrides: str) -> Path:
    spec = adhoc_spec("native", str(log_dir), overrides=SPLIT)
    build_instruct(spec, out, load_config(InstructConfig, {}, list(overrides)), progress=False)
    return out


@pytest.fixture(scope="module")
def mv(log_dir, tmp_path_factory) -> Path:
    """Three views, Qwen2.5-VL boxes (pixels of the 448x252 resize of 320x180 originals)."""
    return _build(log_dir, tmp_path_factory.mktemp("mv") / "mv")


@pytest.fixture(scope="module")
def mf(log_dir, tmp_path_factory) -> Path:
    return _build(log_dir, tmp_path_factory.mktemp("mf") / "mf", "mode=multi_frame", "box_format=internvl")


@pytest.fixture(scope="module")
def drivelm_qa(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dlm") / "qa"
    spec = adhoc_spec("drivelm", str(FIXTURES / "drivelm"))
    build_instruct(spec, out, InstructConfig(mode="drivelm_qa", skip_bad=True), progress=False)
    return out


def _write(path: Path, rows: list) -> Path:
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))
    return path


def _reference_predictions(data: Path, split: str, tmp: Path, turns: str = "last", edit=lambda s: s) -> Path:
    items = eval_items(list(load_dataset_dir(data).rows(split)), turns)
    rows = [{"id": it.id, "prediction": edit(it.reference)} for it in items]
    return _write(tmp / f"pred_{split}_{turns}.jsonl", rows)


def _eval(data: Path, split: str, preds: Path, out: Path, **kw) -> dict:
    return evaluate_vlm(VLMEvalConfig(data=f"{data}:{split}", predictions=str(preds), out=str(out), **kw))


@pytest.mark.parametrize("fixture", ["mv", "mf"])
def test_reference_answers_score_one(fixture, request, tmp_path):
    data = request.getfixturevalue(fixture)
    r = _eval(data, "val", _reference_predictions(data, "val", tmp_path), tmp_path / "out")
    assert r["n"] == len(list(load_dataset_dir(data).rows("val"))) > 0
    assert (r["precision"], r["recall"], r["f1"], r["rouge_l"], r["rouge_l_no_boxes"]) == (1.0, 1.0, 1.0, 1.0, 1.0)
    assert r["unparseable_rate"] == 0.0 and r["missing_predictions"] == 0 and r["rouge_beta"] == 1.0
    assert r["per_camera"] and all(v["f1"] == 1.0 and v["reference"] > 0 for v in r["per_camera"].values())
    expected_cams = {"CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT"} if fixture == "mv" else {"CAM_FRONT"}
    assert set(r["per_camera"]) == expected_cams
    # The objects parsed from the reference text are exactly the row's referred_objects (count and place).
    rows = list(load_dataset_dir(data).rows("val"))
    assert r["objects"]["reference"] == sum(len(x["referred_objects"]) for x in rows)
    assert r["counts"]["reference_objects_not_in_referred_objects"] == 0
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    assert saved["f1"] == 1.0 and saved["box_format"] == ("qwen2.5-vl" if fixture == "mv" else "internvl")
    report = (tmp_path / "out" / "report.md").read_text()
    assert "| CAM_FRONT | 1.0000 | 1.0000 | 1.0000 |" in report
    assert len((tmp_path / "out" / "predictions.jsonl").read_text().splitlines()) == r["n"]


def _shift(text: str) -> str:
    """Every Qwen2.5-VL box moved right by 0.6 of its width: IoU with the original 0.4 / 1.6 = 0.25."""
    def sub(m: re.Match) -> str:
        x1, y1, x2, y2 = parse_box_text(m.group(1), "qwen2.5-vl")
        dx = round(0.6 * (x2 - x1)) or 1
        return f"<box>[{x1 + dx:g}, {y1:g}, {x2 + dx:g}, {y2:g}]</box>"
    return re.sub(r"<box>(.*?)</box>", sub, text)


def test_shifted_boxes_match_nothing(mv, tmp_path):
    r = _eval(mv, "val", _reference_predictions(mv, "val", tmp_path, edit=_shift), tmp_path / "out")
    o = r["objects"]
    assert o["matched"] == 0 and o["predicted"] == o["reference"] > 0
    assert (r["precision"], r["recall"], r["f1"]) == (0.0, 0.0, 0.0)
    assert r["unparseable_rate"] == 0.0  # well-formed, just wrong
    assert 0.5 < r["rouge_l"] < 1.0 and r["rouge_l_no_boxes"] == 1.0  # only the coordinates differ


def test_garbled_and_malformed_are_unparseable(mv, tmp_path):
    items = eval_items(list(load_dataset_dir(mv).rows("val")), "last")
    assert all(REF_BOX_RE.search(it.reference) for it in items)
    garbled = {items[0].id: "Uers const const the the car", items[1].id: "",
               items[2].id: "<ref>In CAM_FRONT, a car</ref><box>[12, 40]</box> and more"}
    rows = [{"id": it.id, "prediction": garbled.get(it.id, it.reference)} for it in items]
    r = _eval(mv, "val", _write(tmp_path / "p.jsonl", rows), tmp_path / "out")
    assert r["counts"]["unparseable"] == 3 and r["unparseable_rate"] == pytest.approx(3 / len(items))
    assert r["counts"]["malformed_boxes"] == 1 and r["counts"]["empty_predictions"] == 1
    assert r["precision"] == 1.0 and r["recall"] < 1.0  # the other answers are the references


def test_missing_predictions_are_reported(mv, tmp_path):
    items = eval_items(list(load_dataset_dir(mv).rows("val")), "last")
    rows = [{"id": it.id, "prediction": it.reference} for it in items[1:]]
    r = _eval(mv, "val", _write(tmp_path / "p.jsonl", rows), tmp_path / "out")
    assert r["missing_predictions"] == 1 and r["missing_ids"] == [items[0].id]
    assert r["counts"]["unparseable"] == 1 and r["recall"] < 1.0 and r["precision"] == 1.0


@pytest.mark.parametrize("line,message,where", [
    ("not json", "malformed JSON", "line 2"),
    ('["a", "b"]', "expected a JSON object", "line 2"),
    ('{"prediction": "x"}', "missing 'id'", "line 2:id"),
    ('{"id": "ID0"}', "missing 'prediction'", "line 2:prediction"),
    ('{"id": "ID0", "prediction": 3}', "prediction must be a string", "line 2:prediction"),
    ('{"id": "nope/000000", "prediction": "x"}', "unknown sample id 'nope/000000'", "line 2:id"),
    ('{"id": "ID0", "prediction": "again"}', "duplicate id", "line 2:id"),
])
def test_bad_prediction_files_are_named(tmp_path, line, message, where):
    known = {"ID0", "ID1"}
    path = _write(tmp_path / "bad.jsonl", [{"id": "ID0", "prediction": "ok"}, line])
    with pytest.raises(LogError) as e:
        load_predictions(str(path), known)
    assert message in str(e.value) and f"{path}:{where}" in str(e.value)


def test_drivelm_turns(drivelm_qa, tmp_path):
    rows = list(load_dataset_dir(drivelm_qa).rows("train"))
    last, every = eval_items(rows, "last"), eval_items(rows, "all")
    assert len(last) == len(rows) and len(every) == sum(len(r["messages"]) - 1 for r in rows) // 2
    assert every[0].id == f"{rows[0]['id']}#1" and every[0].prompt[-1]["role"] == "user"
    r = _eval(drivelm_qa, "train", _reference_predictions(drivelm_qa, "train", tmp_path, "all"), tmp_path / "o",
              turns="all")
    assert r["n"] == len(every) and r["f1"] == 1.0 and r["rouge_l"] == 1.0 and r["unparseable_rate"] == 0.0
    # Traffic-element lists and c-tag refs on the 1600x900 views: every camera scores 1.
    assert {"CAM_FRONT"} <= set(r["per_camera"]) and all(v["f1"] == 1.0 for v in r["per_camera"].values())
    assert r["objects"]["reference"] > 10 and r["counts"]["reference_objects_not_in_referred_objects"] == 0
    # A row-level id is not an item id when every turn is scored: the error says how ids look.
    bad = _write(tmp_path / "rowids.jsonl", [{"id": rows[0]["id"], "prediction": "x"}])
    with pytest.raises(LogError, match="ROW_ID#K"):
        _eval(drivelm_qa, "train", bad, tmp_path / "o2", turns="all")


def test_strip_boxes():
    text = "1. <ref>In CAM_FRONT, a car</ref><box>[1, 2, 3, 4]</box>; spatial: <box>(1,2),(3,4)</box> in CAM_FRONT"
    assert strip_boxes(text).split() == "1. In CAM_FRONT, a car ; spatial: in CAM_FRONT".split()
    assert format_box((0, 0, 1, 1), (1, 1), "qwen2-vl") == "(0,0),(1000,1000)"


def test_cli_generates_with_a_tiny_qwen25vl(mv, tiny_qwen25vl_dir, tmp_path, capsys):
    out = tmp_path / "gen"
    argv = ["eval", "vlm", "--model", str(tiny_qwen25vl_dir), "--data", f"{mv}:val", "--out", str(out),
            "max_examples=2", "batch_size=2", "max_new_tokens=8", "threads=1"]
    assert main(argv) == 0
    assert "| CAM_FRONT |" in capsys.readouterr().out
    r = json.loads((out / "results.json").read_text())
    assert r["n"] == 2 and r["batch_size"] == 2 and r["latency_s_per_sample"] > 0
    assert r["model"] == str(tiny_qwen25vl_dir) and r["processor_pixels"] == [56 * 56, 448 * 448]
    # Random weights write no well-formed grounded answer: both items are unparseable, nothing matches.
    assert r["unparseable_rate"] == 1.0 and r["objects"]["matched"] == 0 and r["objects"]["reference"] > 0
    preds = [json.loads(x) for x in (out / "predictions.jsonl").read_text().splitlines()]
    assert [p["id"] for p in preds] == [it.id for it in eval_items(list(load_dataset_dir(mv).rows("val")), "last")[:2]]
    assert all(isinstance(p["prediction"], str) for p in preds)


def test_cli_rejects_typos_and_needs_model_or_predictions(mv, tmp_path, capsys):
    assert main(["eval", "vlm", "--data", str(mv), "--out", str(tmp_path / "x"), "--predictions", "p", "typo=1"]) != 0
    assert "typo" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert main(["eval", "vlm", "--data", str(mv), "--out", str(tmp_path / "x")]) != 0
    assert "--model" in capsys.readouterr().err


def test_lora_run_folder_is_merged_onto_its_base(mv, tiny_qwen25vl_dir, tmp_path):
    """A run folder whose model/ is a LoRA adapter (base_model_name_or_path: a local folder) generates too."""
    import torch
    from peft import LoraConfig, get_peft_model
    from transformers import AutoModelForImageTextToText

    base = AutoModelForImageTextToText.from_pretrained(tiny_qwen25vl_dir)
    peft_model = get_peft_model(base, LoraConfig(r=2, lora_alpha=4, target_modules=["q_proj", "v_proj"]))
    with torch.no_grad():  # a non-zero update, so merging changes the weights
        for n, p in peft_model.named_parameters():
            if "lora_B" in n:
                p.fill_(0.01)
    peft_model.save_pretrained(tmp_path / "run" / "model")
    cfg = json.loads((tmp_path / "run" / "model" / "adapter_config.json").read_text())
    assert Path(cfg["base_model_name_or_path"]) == Path(tiny_qwen25vl_dir)
    from workbench.train.vlm import load_trained

    merged, _, info = load_trained(str(tmp_path / "run"))  # no workbench_model.json: family from the base
    assert info["family"] == "qwen2.5-vl" and info["processor_kwargs"] == {}
    names = dict(merged.named_parameters())
    assert not any("lora" in n for n in names) and info["path"] == str(tmp_path / "run" / "model")
    q = next(n for n in names if n.endswith("layers.0.self_attn.q_proj.weight"))
    fresh = dict(AutoModelForImageTextToText.from_pretrained(tiny_qwen25vl_dir).named_parameters())[q]
    assert not torch.equal(names[q], fresh)  # the update is merged in
    r = evaluate_vlm(VLMEvalConfig(model=str(tmp_path / "run"), data=f"{mv}:val", out=str(tmp_path / "o"),
                                   max_examples=1, max_new_tokens=4, threads=1))
    assert r["n"] == 1 and r["model"] == str(tmp_path / "run" / "model") and r["latency_s_per_sample"] > 0


def test_batched_generation_equals_one_by_one(drivelm_qa, tiny_qwen25vl_dir, tmp_path):
    """Left padding: dialogues of different lengths answered in one batch get the answers they get alone."""
    answers = []
    for b in (1, 3):
        evaluate_vlm(VLMEvalConfig(model=str(tiny_qwen25vl_dir), data=f"{drivelm_qa}:train",
                                   out=str(tmp_path / f"b{b}"), max_examples=3, batch_size=b, max_new_tokens=6,
                                   threads=1))
        answers.append([json.loads(x)["prediction"] for x in (tmp_path / f"b{b}" / "predictions.jsonl").open()])
    assert len(answers[0]) == 3 and answers[0] == answers[1]
    prompts = eval_items(list(load_dataset_dir(drivelm_qa).rows("train")), "last")[:3]
    assert len({sum(len(m["content"]) for m in it.prompt) for it in prompts}) > 1  # padding was needed


def test_reference_in_another_format_is_an_error(mv, tmp_path):
    """A manifest whose box_format does not match the rows' text is reported with the file and the sample."""
    items = eval_items(list(load_dataset_dir(mv).rows("val")), "last")
    from workbench.evaluate.vlm import score_items

    with pytest.raises(LogError, match=r"val\.jsonl:.*000000:messages: the reference answer has \d+ malformed"):
        score_items(items[:1], [""], "qwen2-vl", 3136, 200704, data_file=str(mv / "val.jsonl"))


def _unloadable_copy(model_dir: Path, dest: Path, info: dict | None = None) -> Path:
    """The model folder with weights that cannot load (so a check that passes reaches a load error)."""
    import shutil

    shutil.copytree(model_dir, dest)
    (dest / "model.safetensors").write_bytes(b"not safetensors")
    if info is not None:
        (dest / "workbench_model.json").write_text(json.dumps(info))
    return dest


def test_model_checks_come_before_the_weights(mv, mf, tiny_qwen25vl_dir, tmp_path):
    from workbench.errors import ConfigError

    broken = _unloadable_copy(tiny_qwen25vl_dir, tmp_path / "plain")
    with pytest.raises(ConfigError, match=r"writes box_format 'qwen2.5-vl' \(qwen2.5-vl\), but .*manifest.json has "
                                          r"'internvl'"):
        evaluate_vlm(VLMEvalConfig(model=str(broken), data=f"{mf}:val", out=str(tmp_path / "o1")))
    # a Qwen2.5-VL run trained at other resize bounds than the set's would answer in another pixel frame
    info = {"recipe": "vlm", "family": "qwen2.5-vl", "min_pixels": 3136, "max_pixels": 12544}
    trained = _unloadable_copy(tiny_qwen25vl_dir, tmp_path / "trained", info)
    with pytest.raises(ConfigError, match=r"trained with min_pixels/max_pixels \(3136, 12544\), but .* built with "
                                          r"\(3136, 200704\)"):
        evaluate_vlm(VLMEvalConfig(model=str(trained), data=f"{mv}:val", out=str(tmp_path / "o2")))
    with pytest.raises(Exception, match="safetensors|header|deserializ|load"):  # forced: past the checks
        evaluate_vlm(VLMEvalConfig(model=str(trained), data=f"{mv}:val", out=str(tmp_path / "o3"),
                                   processor_pixels="dataset"))


def test_resize_bounds_follow_training():
    from workbench.evaluate.vlm_generate import resize_bounds

    data = (3136, 200704)
    plain = {"family": "qwen2-vl", "path": "m"}
    trained = {**plain, "min_pixels": 3136, "max_pixels": 12544}
    assert resize_bounds("auto", plain, "qwen2-vl", data, "x") == data  # not trained here: the build's
    assert resize_bounds("auto", trained, "qwen2-vl", data, "x") == (3136, 12544)  # normalised boxes: as trained
    assert resize_bounds("dataset", trained, "qwen2-vl", data, "x") == data
    assert resize_bounds("model", trained, "qwen2-vl", data, "x") is None
    assert resize_bounds("auto", {"family": "internvl", "path": "m"}, "internvl", data, "x") is None
    same = {**trained, "family": "qwen2.5-vl", "max_pixels": 200704}
    assert resize_bounds("auto", same, "qwen2.5-vl", data, "x") == data
