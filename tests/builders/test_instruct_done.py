"""Issue 10's done-when checks on real inputs: the bundled DriveLM sample (6 cameras + its scene's CAN bus) in
every mode, the nuScenes scene-0061 fixture, and native logs with crashed / stopped vehicles."""

from __future__ import annotations

import json
import random
import re
from collections import Counter
from pathlib import Path

import cv2
import pytest

from workbench.agent.scene import CriticalObjectPolicy, critical_contexts
from workbench.builders.instruct import InstructConfig, build_instruct, iter_rows
from workbench.builders.scene_answer import BoxStyle, render_answer
from workbench.logs.spec import adhoc_spec, load_spec

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "tests" / "fixtures"


def check_build(out: Path) -> list[dict]:
    """The checks every build must pass; returns its rows."""
    rows = [r for split in json.loads((out / "stats.json").read_text())["samples"] for r in iter_rows(out, split)]
    assert rows
    for r in rows:
        text = "\n".join(m["content"] for m in r["messages"])
        assert not re.search(r"<c\d+,", text), r["id"]  # no raw DriveLM tag
        for ref in re.findall(r"<ref>(.*?)</ref>", text):
            assert not re.search(r"\(c\d+\)", ref), ref  # no tag id in a ref
        assert text.count("<image>") == len(r["images"]) == len(r["image_sizes"])
        for path, (w, h), (sw, sh) in zip(r["images"], r["image_sizes"], r["source_image_sizes"]):
            img = cv2.imread(str(out / path))
            assert img.shape[:2] == (h, w)
            assert abs(w / h - sw / sh) / (sw / sh) <= 0.02  # geometry kept
        assert "not given" not in text and "not known" not in text
        if r["mode"] == "multi_frame" and r["referred_objects"]:
            elab = r["messages"][-1]["content"].partition("\nElaboration:\n")[2]
            assert elab.count("Object ") >= len(r["referred_objects"]) and "trend: " in elab
    return rows


@pytest.fixture(scope="module")
def drivelm_spec():
    return load_spec(REPO / "datasets" / "drivelm-sample.yaml")


@pytest.mark.parametrize("box_format", ["qwen2.5-vl", "internvl"])
def test_drivelm_sample_multi_view(drivelm_spec, tmp_path, box_format):
    stats = build_instruct(drivelm_spec, tmp_path / "mv", InstructConfig(box_format=box_format), progress=False)
    rows = check_build(tmp_path / "mv")
    assert stats["samples"] == {"train": 5} and all(len(r["images"]) == 6 for r in rows)
    first = next(r for r in rows if r["id"].endswith("/000000"))["messages"][-1]["content"]
    # Ego speed from scene-0368's CAN bus (20.0 km/h = 5.6 m/s); DriveLM's appearance text in the refs.
    assert "5.6 m/s" in first and "\nElaboration:\nObject 1: semantic: " in first
    assert re.search(r"<ref>In CAM_FRONT, a (white|black|red) [a-z]+ ahead", first)
    assert stats["image_tokens"]["max"] == (6 * 146 if box_format == "qwen2.5-vl" else 6 * 770)
    card = (tmp_path / "mv" / "README.md").read_text()
    assert "--val_dataset" not in card and "eval_dataset" not in card  # the build has no val split
    assert ("template: intern_vl" in card and "--template internvl_hf" in card and "crop_to_patches: true" in card) \
        if box_format == "internvl" else ("template: qwen2_vl" in card and "--template qwen2_5_vl" in card)


def test_drivelm_sample_qa_fully_converted(drivelm_spec, tmp_path):
    stats = build_instruct(drivelm_spec, tmp_path / "qa", InstructConfig(mode="drivelm_qa"), progress=False)
    rows = check_build(tmp_path / "qa")
    assert stats["counters"]["qa_turns"] == 479 and sum(len(r["messages"]) // 2 for r in rows) == 479
    text = "\n".join(m["content"] for r in rows for m in r["messages"])
    assert "<ref>In CAM_FRONT, the white sedan</ref><box>" in text
    assert "(traffic light, red, 1277.86" not in text and "a traffic light (red)</ref><box>" in text
    # Only the front camera: turns about the back are dropped and counted, never trained on.
    front = build_instruct(drivelm_spec, tmp_path / "front", InstructConfig(mode="drivelm_qa", cameras=["CAM_FRONT"]),
                           progress=False)
    c = front["counters"]
    assert c["qa_turns"] + c["qa_dropped_unanswerable"] + c.get("qa_dropped_camera_missing", 0) == 479
    assert c["qa_dropped_unanswerable"] >= 43  # the issue counted 43 questions about the back / behind
    for r in check_build(tmp_path / "front"):
        assert not any("back of the ego" in m["content"] or "behind the ego" in m["content"] for m in r["messages"])


def test_nuscenes_wording_varies_enough():
    """No single answer exceeds 5 % of the nuScenes sample's multi-view answers (its one key frame, rendered
    with 40 sample seeds as 40 frames of the same scene would be)."""
    spec = adhoc_spec("nuscenes", str(FIXTURES / "nuscenes_tables_scene0061"),
                      overrides=["split.mode=fraction", "split.val_fraction=0"])
    frame = next(spec.reader().iter_episodes()).frames[0]
    views = sorted(frame.cameras)
    ctxs = critical_contexts(frame, CriticalObjectPolicy(cameras=views))
    answers = [render_answer(frame, ctxs, random.Random(f"{s}:multi_view:x"), BoxStyle("qwen2.5-vl"), cameras=views)
               for s in range(40)]
    assert Counter(answers).most_common(1)[0][1] / len(answers) <= 0.05
    assert "In view: " in answers[0] or "The views show " in answers[0] or "Visible: " in answers[0]


def test_crashed_and_stopped_vehicles_multi_frame(tmp_path):
    """The simulator marks vehicles ``vehicle.crashed`` / ``vehicle.stopped``: the text says so."""
    from workbench.logs.native import write_episode
    from workbench.testing.camera_logs import synthetic_episode

    ep, images = synthetic_episode("crash", n_frames=6)
    for f in ep.frames:
        for o in f.objects:
            if o.track_id == "lead":
                o.velocity, o.attributes = (0.0, 0.0), ["vehicle.crashed"]
            if o.track_id == "left":  # the truck beside ego
                o.velocity, o.attributes = (0.0, 0.0), ["vehicle.stopped"]
    write_episode(ep, tmp_path / "log", images=images)
    spec = adhoc_spec("native", str(tmp_path / "log"), overrides=["split.mode=fraction", "split.val_fraction=0"])
    build_instruct(spec, tmp_path / "mf", InstructConfig(mode="multi_frame"), progress=False)
    rows = check_build(tmp_path / "mf")
    ans = rows[-1]["messages"][-1]["content"]
    assert "a crashed car 1" in ans and "trend: crashed" in ans and "standing still" not in ans.split("crashed car")[1][:40]
    assert "crashed" in ans.split("trend: crashed")[1] or "wreck" in ans
    build_instruct(spec, tmp_path / "mv", InstructConfig(), progress=False)
    mv = check_build(tmp_path / "mv")[0]["messages"][-1]["content"]
    assert "crashed car" in mv and ("stopped in traffic" in mv or "stopped, waiting" in mv)
