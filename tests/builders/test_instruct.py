"""build instruct end to end on synthetic native logs, the CARLA fixture and the DriveLM excerpt."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from workbench.builders.boxes import format_box, qwen_image_tokens, smart_resize
from workbench.builders.instruct import (
    InstructConfig,
    build_instruct,
    iter_rows,
    load_instruct_dataset,
    to_hf_messages,
)
from workbench.config import load_config
from workbench.errors import ConfigError, LogError
from workbench.logs.spec import adhoc_spec
from workbench.testing.camera_logs import make_synthetic_log

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
SPLIT = ["split.mode=lists", "split.train=[ep000, ep001]", "split.val=[ep002]"]


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory) -> Path:
    return make_synthetic_log(tmp_path_factory.mktemp("log"), n_episodes=3, n_frames=6)


@pytest.fixture(scope="module")
def spec(log_dir):
    return adhoc_spec("native", str(log_dir), overrides=SPLIT)


@pytest.fixture(scope="module")
def built(spec, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mv") / "out"
    build_instruct(spec, out, load_config(InstructConfig, {}, ["shard_size=4"]), progress=False)
    return out


@pytest.fixture(scope="module")
def tiny_processor(tiny_qwen25vl_processor_dir):
    from transformers import AutoProcessor

    return AutoProcessor.from_pretrained(tiny_qwen25vl_processor_dir)


def test_multi_view_golden(built, log_dir):
    rows = {r["id"]: r for r in iter_rows(built, "train")}
    assert len(rows) == 12 and len(list(iter_rows(built, "val"))) == 6  # split by episode
    r = rows["ep000/000000"]
    assert r["images"] == [f"images/ep000/{c}/000000.jpg" for c in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT")]
    user = r["messages"][1]["content"]
    assert user.startswith("CAM_FRONT: <image>\nCAM_FRONT_LEFT: <image>\nCAM_FRONT_RIGHT: <image>\n")
    answer = r["messages"][2]["content"]
    assert answer.startswith("Summary: ") and "\nElaboration:\n" in answer
    # Lead car: centre (14, 0.2) m, so 14.0 m; projected box (132.0, 83.1, 183.4, 101.4) on 320x180,
    # Qwen2.5-VL pixels on the 448x252 file (aspect kept, 28-px multiples): x * 1.4, y * 1.4 -> [185, 116, 257, 142].
    assert r["image_sizes"] == [[448, 252]] * 3 and r["source_image_sizes"] == [[320, 180]] * 3
    assert "objects" not in r  # ms-swift's reserved column name
    lead = next(o for o in r["referred_objects"] if o["track_id"] == "lead")
    assert lead["xyxy"] == [132.0, 83.1, 183.4, 101.4] and lead["image_size"] == [320, 180]
    assert lead["distance_m"] == pytest.approx(14.001) and lead["camera"] == "CAM_FRONT" and lead["image_index"] == 0
    assert "<ref>In CAM_FRONT, a car 14 m ahead in the ego lane, " in answer
    assert "</ref><box>[185, 116, 257, 142]</box>" in answer
    assert "14.0 m ahead" in answer  # elaboration distance
    light = next(o for o in r["referred_objects"] if o["track_id"] == "light")
    assert light["category"] == "traffic_light" and "red traffic light" in answer and "stop before the stop line" in answer
    # Every box in the referred_objects field lies inside its original image; the image keeps its aspect ratio.
    import cv2
    for row in rows.values():
        assert sum(m["content"].count("<image>") for m in row["messages"]) == len(row["images"])
        for o in row["referred_objects"]:
            x1, y1, x2, y2 = o["xyxy"]
            assert 0 <= x1 < x2 <= o["image_size"][0] and 0 <= y1 < y2 <= o["image_size"][1]
    assert cv2.imread(str(built / r["images"][0])).shape == (252, 448, 3)
    stats = json.loads((built / "stats.json").read_text())
    assert stats["samples"] == {"train": 12, "val": 6}
    assert stats["objects_per_category"]["traffic_light"] == 18 and stats["bad"] == 0
    info = json.loads((built / "dataset_info.json").read_text())
    assert info["leapvad_instruct_train"]["file_name"] == "train.jsonl"
    assert info["leapvad_instruct_train"]["tags"]["assistant_tag"] == "assistant"
    card = (built / "README.md").read_text()
    assert card.startswith("---\nconfigs:")
    # Exact commands for this build: both splits, the Qwen2.5-VL templates, a cutoff above the longest sample.
    assert "swift sft" in card and "--template qwen2_5_vl" in card and "--val_dataset val.jsonl" in card
    assert "template: qwen2_vl" in card and "eval_dataset: leapvad_instruct_val" in card
    assert f"cutoff_len: {stats['recommended_cutoff_len']}" in card and stats["recommended_cutoff_len"] > stats["num_tokens"]["max"]
    assert stats["length_method"] == "estimate" and "**estimated**" in card  # no tokenizer: never claimed exact
    assert stats["answers"]["total"] == 18 and stats["answers"]["distinct"] >= 17
    assert (built / "config.yaml").exists()


@pytest.mark.parametrize("box_format,expected", [("qwen-vl", "(412,462),(573,563)"), ("qwen2-vl", "(412,462),(573,563)"),
                                                 ("internvl", "[[412, 462, 573, 563]]")])
def test_other_box_formats(spec, tmp_path, box_format, expected):
    # Lead car box (132.0, 83.1, 183.4, 101.4) on 320x180: 412.5 -> 412 (half to even), 461.7 -> 462,
    # 573.1 -> 573, 563.3 -> 563.
    out = tmp_path / box_format
    cfg = load_config(InstructConfig, {}, [f"box_format={box_format}", "image_size=0", "shard_size=50"])
    one = adhoc_spec("native", str(spec.input), overrides=["split.mode=lists", "split.train=[ep000]"])
    build_instruct(one, out, cfg, progress=False)
    r = next(x for x in iter_rows(out, "train") if x["id"] == "ep000/000000")
    lead = next(o for o in r["referred_objects"] if o["track_id"] == "lead")
    text = format_box(lead["xyxy"], tuple(lead["image_size"]), box_format)
    assert text == expected
    assert f"<box>{text}</box>" in r["messages"][-1]["content"]
    assert r["image_sizes"][0] == [320, 180]  # image_size=0 keeps the originals


def test_datasets_round_trip(built):
    ds = load_instruct_dataset(built, "train")
    rows = list(iter_rows(built, "train"))
    assert len(ds) == len(rows)
    assert ds[0]["messages"] == rows[0]["messages"] and ds[0]["id"] == rows[0]["id"]
    assert ds[0]["referred_objects"][0]["xyxy"] == rows[0]["referred_objects"][0]["xyxy"]
    assert ds[0]["images"][0].size == (448, 252)
    import datasets

    plain = datasets.load_dataset(str(built), split="val")  # README configs -> data/val-*.parquet
    assert len(plain) == 6 and plain[0]["images"][0].startswith("images/ep002/")


def test_resume_and_workers_byte_identical(spec, built, tmp_path):
    cfg = load_config(InstructConfig, {}, ["shard_size=4", "workers=2"])
    out = tmp_path / "w2"
    build_instruct(spec, out, cfg, progress=False)
    ref = tree_digest(built)
    ignore = {"config.yaml", "manifest.json"}  # record workers=2 (and the config's hash)
    assert {k: v for k, v in tree_digest(out).items() if k not in ignore} == {k: v for k, v in ref.items() if k not in ignore}
    m1, m2 = (json.loads((d / "manifest.json").read_text()) for d in (built, out))
    assert m1["files"].keys() == m2["files"].keys() and m1["config"]["workers"] == 1 and m2["config"]["workers"] == 2
    assert {k: v for k, v in m1["files"].items() if k != "config.yaml"} == \
        {k: v for k, v in m2["files"].items() if k != "config.yaml"}
    # Simulate a kill: one shard unfinished (no marker, a torn temp file), the merged outputs gone.
    (out / "shards" / "train-00001.done").unlink()
    (out / "shards" / ".train-00001.jsonl.tmp-999").write_text("torn")
    (out / "shards" / "train-00001.jsonl").write_text("garbage")
    for name in ("train.jsonl", "stats.json", "README.md", "manifest.json"):
        (out / name).unlink()
    build_instruct(spec, out, cfg, progress=False)
    got = tree_digest(out)  # the torn temp file is cleaned up too
    assert {k: v for k, v in got.items() if k not in ignore} == {k: v for k, v in ref.items() if k not in ignore}
    # Other arguments into the same folder: refused, nothing overwritten.
    with pytest.raises(ConfigError, match="other arguments"):
        build_instruct(spec, out, load_config(InstructConfig, {}, ["shard_size=4", "box_format=internvl"]), progress=False)


def test_bad_record_and_skip_bad(log_dir, tmp_path):
    bad_log = tmp_path / "log"
    shutil.copytree(log_dir, bad_log)
    broken = bad_log / "ep001" / "images" / "CAM_FRONT" / "000002.png"
    broken.write_bytes(b"not an image")
    spec = adhoc_spec("native", str(bad_log), overrides=SPLIT)
    with pytest.raises(LogError, match=r"ep001/000002.*cannot read or decode image") as e:
        build_instruct(spec, tmp_path / "a", InstructConfig(), progress=False)
    assert "000002.png" in str(e.value) and "--skip-bad" in str(e.value)
    stats = build_instruct(spec, tmp_path / "b", InstructConfig(skip_bad=True), progress=False)
    assert stats["bad"] == 1 and stats["samples"]["train"] == 11
    assert stats["bad_items"][0]["item"] == "ep001/000002"


def test_multi_frame(spec, tmp_path):
    out = tmp_path / "mf"
    stats = build_instruct(spec, out, InstructConfig(mode="multi_frame", box_format="qwen2-vl"), progress=False)
    assert stats["samples"] == {"train": 4, "val": 2}  # frames 4, 5 of each episode have 5 frames of history
    r = next(x for x in iter_rows(out, "train") if x["id"] == "ep000/000004")
    assert r["images"] == [f"images/ep000/CAM_FRONT/{i:06d}.jpg" for i in range(5)]
    assert r["messages"][1]["content"].count("<image>") == 5 and "Frame 5 (current): <image>" in r["messages"][1]["content"]
    summary, _, elab = r["messages"][2]["content"].partition("\nElaboration:\n")
    lead = next(o for o in r["referred_objects"] if o["track_id"] == "lead")
    assert lead["image_index"] == 4
    # Lead car at t = 2 s: x = 12 m (14 m at t = 0), speed 5 - 0.5 t = 4 m/s: decelerating, approaching.
    box = format_box(lead["xyxy"], (320, 180), "qwen2-vl")
    assert "<ref>In CAM_FRONT, a car 12 m ahead in the ego lane" in summary and f"<box>{box}</box> (approaching)" in summary
    line = next(x for x in elab.splitlines() if f"<box>{box}</box>" in x)
    assert "velocity: 4.0 m/s, decelerating (-0.5 m/s²); trend: approaching; distance: 12.0 m now, 2.0 m closer " \
           "than 2.0 s ago" in line and "reasoning: " in line
    assert "Over the last 2.0 s ego" in summary or "Ego held its speed" in summary
    # The red light is static, not "stopped"; every critical object of the clip has an elaboration line.
    assert "trend: static" in elab and len(elab.splitlines()) == len(r["referred_objects"])


def test_multi_frame_dedup_and_empty_cap(tmp_path):
    """Byte-identical clips are dropped and counted; samples with nothing critical are capped at 20 %."""
    from workbench.logs.native import write_episode
    from workbench.testing.camera_logs import synthetic_episode

    ep, images = synthetic_episode("frozen", n_frames=12)
    for f in ep.frames[6:]:
        f.objects = []  # nothing critical in the second half
    frozen = {i: images[0] for i in images}  # every frame the same image: all clips identical
    root = tmp_path / "log"
    write_episode(ep, root, images=frozen)
    spec = adhoc_spec("native", str(root), overrides=["split.mode=fraction", "split.val_fraction=0"])
    stats = build_instruct(spec, tmp_path / "a", InstructConfig(mode="multi_frame"), progress=False)
    assert stats["samples"] == {"train": 1} and stats["counters"]["duplicate_clips"] == 7
    stats = build_instruct(spec, tmp_path / "b", InstructConfig(mode="multi_frame", dedup_clips=False), progress=False)
    # 8 clips (frames 4..11); frames 6..11 are empty: 2 full ones allow int(0.2 * 2 / 0.8) = 0 empty ones.
    assert stats["samples"] == {"train": 2} and stats["counters"]["empty_capped"] == 6
    stats = build_instruct(spec, tmp_path / "c", InstructConfig(mode="multi_frame", dedup_clips=False,
                                                                max_empty_share=0.5), progress=False)
    assert stats["samples"] == {"train": 4} and stats["counters"]["empty_kept"] == 2


def test_cutoff_and_processor(spec, tiny_processor, tmp_path):
    tok_dir = tmp_path / "tok"
    tiny_processor.save_pretrained(tok_dir)
    one = adhoc_spec("native", str(spec.input), overrides=["split.mode=lists", "split.train=[ep000]"])
    out = tmp_path / "tok_out"
    stats = build_instruct(one, out, InstructConfig(tokenizer=str(tok_dir), cutoff_len=100_000), progress=False)
    assert stats["answer_tokens"]["max"] > 50 and stats["dropped_over_cutoff"] == 0
    assert stats["length_method"] == "tokenizer"
    row = next(iter_rows(out, "train"))
    # The real processor expands each 448x252 image (aspect kept) into Qwen2.5-VL's pad tokens: 144 each.
    assert smart_resize(252, 448, max_pixels=448 * 448) == (252, 448)
    enc = tiny_processor.apply_chat_template(to_hf_messages(row, out), tokenize=True, return_dict=True,
                                             return_assistant_tokens_mask=True)
    ids = list(enc["input_ids"][0])
    assert ids.count(tiny_processor.image_token_id) == 3 * qwen_image_tokens(252, 448, max_pixels=448 * 448) == 432
    assert enc["image_grid_thw"].shape[0] == len(row["images"]) == 3
    assert [list(t) for t in enc["image_grid_thw"]] == [[1, 18, 32]] * 3  # the file's own size: no resize
    assert len(ids) == row["num_tokens"]  # the builder's count is exact
    assert row["image_tokens"] == 3 * (144 + 2)
    assert 0 < sum(enc["assistant_masks"][0]) < len(ids)
    # The estimate without a tokenizer is an upper bound of the exact count.
    est = build_instruct(one, tmp_path / "est", InstructConfig(), progress=False)
    assert est["num_tokens"]["max"] >= stats["num_tokens"]["max"]
    # A cutoff under the sample length drops (and counts) every sample instead of truncating.
    stats2 = build_instruct(one, tmp_path / "tok_out2", InstructConfig(tokenizer=str(tok_dir), cutoff_len=row["num_tokens"] - 1),
                            progress=False)
    assert stats2["dropped_over_cutoff"] >= 1 and stats2["samples"].get("train", 0) < 6


def test_carla_fixture(tmp_path):
    src = FIXTURES / "carla_tiny"  # a committed fixture: missing means a broken checkout, so no skip
    spec = adhoc_spec("carla", str(src), overrides=["split.mode=lists", "split.train=[weather_1/Town03_route_02]"])
    out = tmp_path / "carla"
    build_instruct(spec, out, InstructConfig(box_format="qwen2-vl", include_empty=False), progress=False)
    rows = list(iter_rows(out, "train"))
    assert rows, "the CARLA fixture has frames with a car ahead"
    r = rows[0]
    ped_or_car = {o["category"] for o in r["referred_objects"]}
    assert "car" in ped_or_car
    assert all(o["image_size"] == [32, 16] for o in r["referred_objects"])  # projected on the original 32x16 images
    assert "<ref>In CAM_FRONT, a car " in r["messages"][-1]["content"]


def test_drivelm_fixture(tmp_path):
    """The test fixture holds the 6 images of one key frame (the other 4 frames' are missing: skip_bad)."""
    src = FIXTURES / "drivelm"
    assert (src / "data").is_dir(), f"{src}/data is missing: a broken checkout"
    spec = adhoc_spec("drivelm", str(src))
    frames = [f for ep in spec.reader().iter_episodes() for f in ep.frames if len(f.cameras) == 6]
    assert len(frames) == 1, "the DriveLM fixture has all 6 cameras of one key frame"
    f = frames[0]
    out = tmp_path / "dl"
    cfg = InstructConfig(mode="drivelm_qa", skip_bad=True, qa_turns_per_sample=0)
    stats = build_instruct(spec, out, cfg, progress=False)
    rows = {r["source"]["token"]: r for r in iter_rows(out, "train")}
    r = rows[f.token]
    assert r["images"][0] == f"images/{f.episode_id}/CAM_FRONT/{f.index:06d}.jpg" and len(r["images"]) == 6
    assert len(r["messages"]) == 1 + 2 * len(f.qa)  # all 6 views given: no turn dropped
    text = "\n".join(m["content"] for m in r["messages"])
    assert_no_raw_tags(text)
    infos = f.extras["drivelm_objects"]
    for o in f.objects:
        b = o.boxes_2d.get(infos[o.track_id]["camera"])
        coords = format_box(b.xyxy, (1600, 900), "qwen2.5-vl", fed_size=(448, 252), max_pixels=448 * 448)
        look = infos[o.track_id]["visual_description"].rstrip(".")
        ref = f"<ref>In {infos[o.track_id]['camera']}, the {look[0].lower() + look[1:]}</ref><box>{coords}</box>"
        assert ref in text, ref  # DriveLM's appearance text and the key object's box
        row_obj = next(x for x in r["referred_objects"] if x["track_id"] == o.track_id)
        assert row_obj["xyxy"] == list(b.xyxy) and row_obj["image_size"] == [1600, 900]
    # Asking for the object's look names it neutrally, so the question does not give the answer away.
    q = next(m["content"] for m in r["messages"] if "visual description of" in m["content"])
    assert "<ref>In CAM_FRONT, the object</ref><box>" in q
    assert stats["counters"]["qa_turns"] == len(f.qa) and stats["bad"] == 4
    # With only the front camera, turns about other cameras or about the back are dropped and counted.
    front = build_instruct(spec, tmp_path / "front", InstructConfig(mode="drivelm_qa", skip_bad=True,
                                                                    cameras=["CAM_FRONT"]), progress=False)
    c = front["counters"]
    assert c["qa_dropped_unanswerable"] > 0  # e.g. "What are objects to the back of the ego car?"
    assert c["qa_turns"] + c["qa_dropped_unanswerable"] + c.get("qa_dropped_camera_missing", 0) == len(f.qa)
    for row in iter_rows(tmp_path / "front", "train"):
        body = "\n".join(m["content"] for m in row["messages"])
        assert_no_raw_tags(body) and "CAM_BACK" not in body and "back of the ego" not in body
        assert {x["camera"] for x in row["referred_objects"]} <= {"CAM_FRONT"}


def assert_no_raw_tags(text: str) -> bool:
    """No DriveLM c-tag left and no tag id in a ref (the done-when checks of issue 10)."""
    import re

    assert not re.search(r"<c\d+,", text), re.search(r".{40}<c\d+,.{40}", text)
    for ref in re.findall(r"<ref>(.*?)</ref>", text):
        assert not re.search(r"\(c\d+\)", ref), ref
    return True


def test_mixed_text_and_image_warning(tmp_path):
    from workbench.builders.instruct import compute_stats

    base = {"messages": [{"role": "assistant", "content": "x"}], "referred_objects": [], "answer_tokens": 1,
            "num_tokens": 2, "image_tokens": 0, "length_method": "estimate", "image_sizes": [],
            "source_image_sizes": []}
    rows = [{**base, "id": "a", "images": ["x.jpg"], "image_sizes": [[28, 28]], "source_image_sizes": [[28, 28]]},
            {**base, "id": "b", "images": []}]
    (tmp_path / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    stats = compute_stats(tmp_path, {"splits": {"train": 2}, "counters": {}, "bad": []}, InstructConfig())
    assert stats["warnings"] and "1 text-only and 1 image samples" in stats["warnings"][0]
    assert stats["answers"]["most_frequent"] == "x" and stats["answers"]["most_frequent_share"] == 1.0


def test_bench_smoke(tmp_path):
    from workbench.bench.instruct import bench_build_instruct

    res = bench_build_instruct(workers=(1,), n_episodes=1, n_frames=2, width=320, height=180, work_dir=tmp_path)
    assert res["images"] == 6 and res["samples"] == 2
    run = res["runs"][0]
    assert run["workers"] == 1 and run["images_per_s"] > 0 and run["floor_images_per_s"] > 0
    assert run["ratio"] == pytest.approx(run["images_per_s"] / run["floor_images_per_s"], rel=0.01)


def test_tiny_model_trains_on_a_sample(built, tiny_qwen25vl_dir):
    import torch
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    assert (tiny_qwen25vl_dir / "config.json").exists() and (tiny_qwen25vl_dir / "model.safetensors").exists()
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_qwen25vl_dir)
    proc = AutoProcessor.from_pretrained(tiny_qwen25vl_dir)
    row = next(iter_rows(built, "train"))
    enc = proc.apply_chat_template(to_hf_messages(row, built), tokenize=True, return_dict=True,
                                   return_assistant_tokens_mask=True, return_tensors="pt")
    # 448x252 files capped at 112x112 pixels: smart_resize -> 84x140, 15 tokens each.
    assert list(enc["input_ids"][0]).count(proc.image_token_id) == 3 * qwen_image_tokens(252, 448, max_pixels=112 * 112) == 45
    labels = torch.where(enc["assistant_masks"].bool(), enc["input_ids"], torch.full_like(enc["input_ids"], -100))
    out = model(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"], pixel_values=enc["pixel_values"],
                image_grid_thw=enc["image_grid_thw"], labels=labels)
    assert torch.isfinite(out.loss) and out.loss.item() > 0
    out.loss.backward()
    assert model.lm_head.weight.grad is not None


def test_overwrite_rebuilds_cleanly(spec, tmp_path):
    out = tmp_path / "ow"
    build_instruct(spec, out, load_config(InstructConfig, {}, ["shard_size=2"]), progress=False)
    assert (out / "shards" / "train-00005.done").exists()
    stats = build_instruct(spec, out, load_config(InstructConfig, {}, ["shard_size=50", "box_format=internvl",
                                                                      "overwrite=true"]), progress=False)
    assert stats["samples"] == {"train": 12, "val": 6}
    assert not (out / "shards" / "train-00005.done").exists()  # no stale shard of the old plan
    assert "[[" in next(iter_rows(out, "train"))["messages"][-1]["content"]


def test_nuscenes_fixture_golden(tmp_path):
    src = FIXTURES / "nuscenes_tables_scene0061"
    assert src.is_dir(), f"{src} is missing: a broken checkout"
    spec = adhoc_spec("nuscenes", str(src), overrides=["split.mode=fraction", "split.val_fraction=0"])
    frame = next(spec.reader().iter_episodes()).frames[0]
    out = tmp_path / "nus"
    cams = ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT"]
    build_instruct(spec, out, InstructConfig(cameras=cams), progress=False)
    r = next(iter_rows(out, "train"))
    assert r["images"] == [f"images/scene-0061/{c}/000000.jpg" for c in cams]
    assert r["source"]["token"] == frame.token
    answer = r["messages"][-1]["content"]
    by_id = {o.track_id: o for o in frame.objects}
    assert r["referred_objects"], "scene-0061's first sample has critical objects ahead"
    for o in r["referred_objects"]:
        src_obj = by_id[o["track_id"]]
        b = src_obj.boxes_2d[o["camera"]]
        assert o["xyxy"] == list(b.xyxy) and o["image_size"] == [1600, 900]
        assert o["distance_m"] == pytest.approx(src_obj.distance) and o["category"] == src_obj.category
        coords = format_box(b.xyxy, (1600, 900), "qwen2.5-vl", fed_size=(448, 252), max_pixels=448 * 448)
        assert f"<ref>In {o['camera']}, {'an' if o['category'][0] in 'aeiou' else 'a'} " in answer
        assert f"</ref><box>{coords}</box>" in answer
        assert f"{src_obj.distance:.1f} m" in answer  # the elaboration's distance


def test_pick_history_at_10hz():
    from workbench.builders.instruct import pick_history
    from workbench.logs.schema import Frame

    frames = [Frame("e", i, i * 100_000) for i in range(30)]  # 10 Hz
    clip = pick_history(frames, 29, 5, 2.0)
    assert [f.index for f in clip] == [9, 14, 19, 24, 29]  # every 5th frame, the last current
    assert pick_history(frames, 15, 5, 2.0) is None  # 2 s of history needed, 1.5 s there
    gappy = [f for f in frames if f.index not in (18, 19, 20)]
    assert pick_history(gappy, len(gappy) - 1, 5, 2.0) is None  # no frame within 0.125 s of t = 1.9 s


def test_tokenizer_belongs_to_the_processor(tmp_path):
    import pickle

    import workbench.builders.instruct as instruct
    from workbench.builders.instruct import InstructProcessor
    from workbench.testing.tiny_models import build_tiny_tokenizer

    build_tiny_tokenizer(tmp_path / "tok")
    p = InstructProcessor(InstructConfig(tokenizer=str(tmp_path / "tok")), str(tmp_path / "out"), None)
    tok = p.tokenizer
    assert tok is p.tokenizer and len(tok("a car ahead")["input_ids"]) > 0
    copy = pickle.loads(pickle.dumps(p))
    assert copy._tokenizer is None and copy.tokenizer is not tok
    assert not hasattr(instruct, "_TOKENIZERS")



def test_drivelm_key_frames_without_qa_are_counted(tmp_path):
    # A QA build leaves out key frames without QA: counted in stats.json, not silently.
    src = tmp_path / "drivelm"
    shutil.copytree(Path(__file__).resolve().parents[1] / "fixtures" / "drivelm", src)
    path = next(src.rglob("*.json"))
    data = json.loads(path.read_text())
    scene = next(iter(data))
    frames = list(data[scene]["key_frames"].values())
    del frames[0]["QA"]
    path.write_text(json.dumps(data))
    stats = build_instruct(adhoc_spec("drivelm", str(src)), tmp_path / "qa",
                           InstructConfig(mode="drivelm_qa", skip_bad=True), progress=False)
    assert json.dumps(stats).count('"frames_without_qa": 1') >= 1
