"""preview: PNGs + HTML, and the text boxes decode back onto the objects' boxes."""

from __future__ import annotations

import re

import cv2
import pytest

from workbench.builders.boxes import parse_box
from workbench.builders.instruct import InstructConfig, build_instruct, iter_rows
from workbench.builders.preview import render_preview
from workbench.cli import main
from workbench.errors import ConfigError
from workbench.logs.spec import adhoc_spec
from workbench.testing.camera_logs import make_synthetic_log


@pytest.mark.parametrize("box_format", ["qwen2.5-vl", "internvl"])
def test_preview_and_decoded_boxes(tmp_path, box_format):
    log = make_synthetic_log(tmp_path / "log", n_episodes=1, n_frames=3)
    out = tmp_path / "out"
    build_instruct(adhoc_spec("native", str(log)), out, InstructConfig(box_format=box_format), progress=False)
    row = next(iter_rows(out, "train"))
    answer = row["messages"][-1]["content"]
    lead = next(o for o in row["referred_objects"] if o["track_id"] == "lead")
    w, h = row["image_sizes"][lead["image_index"]]
    text = re.search(r"<ref>In CAM_FRONT, a car [^<]*</ref><box>(.*?)</box>", answer).group(1)
    got = parse_box(text, (w, h), box_format, fed_size=(w, h), min_pixels=3136, max_pixels=448 * 448)
    ow, oh = lead["image_size"]
    want = [lead["xyxy"][0] * w / ow, lead["xyxy"][1] * h / oh, lead["xyxy"][2] * w / ow, lead["xyxy"][3] * h / oh]
    assert got == pytest.approx(want, abs=1.0)  # rounding of the rendered integers only

    index = render_preview(out, n=2)
    pngs = sorted(index.parent.glob("sample_*.png"))
    assert len(pngs) == 2
    img = cv2.imread(str(pngs[0]))
    # three 448x252 views side by side, each shown 448 px high, the legend below them
    assert img.shape[1:] == (3 * 796, 3) and img.shape[0] > 448
    assert (img[448:] == 255).mean() > 0.8  # the legend is dark text on white
    page = index.read_text()
    assert "ep000/000000" in page and "class='ref'" in page and box_format in page
    # The refs are listed beside the image, numbered like the red labels, with their box text.
    listing = re.search(r"<div class='row'><img src='sample_000.png'><div class='refs'>.*?<ol>(.*?)</ol>", page).group(1)
    assert "<li>In CAM_FRONT, a car" in listing and f"<code>{text}</code>" in listing
    # Captions and markers sit on filled backgrounds: the camera caption's box is black, not the image.
    assert (img[2:12, 2:40] == 0).mean() > 0.5


def test_preview_cli_and_errors(tmp_path):
    log = make_synthetic_log(tmp_path / "log", n_episodes=1, n_frames=2)
    out = tmp_path / "out"
    assert main(["build", "instruct", "--source", "native", "--input", str(log), "--out", str(out),
                 "box_format=qwen2-vl", "split.val_fraction=0"]) == 0
    assert main(["preview", str(out), "--n", "16", "--out", str(tmp_path / "pv")]) == 0
    assert len(list((tmp_path / "pv").glob("*.png"))) == 2  # only 2 samples exist
    with pytest.raises(ConfigError, match="does not exist"):
        render_preview(out, split="val")
    assert main(["preview", str(tmp_path)]) == 2  # not a build folder: clear error, non-zero exit


def test_refs_listed_once():
    from workbench.builders.preview import _refs

    ref = "<ref>In CAM_FRONT, a car (c1)</ref><box>[1, 2, 30, 40]</box>"
    row = {"messages": [{"role": "user", "content": f"Where is {ref}?"},
                        {"role": "assistant", "content": f"{ref} is ahead of <ref>In CAM_FRONT, a bus</ref><box>[5, 6, 7, 8]</box>."}]}
    assert _refs(row) == [("In CAM_FRONT, a car (c1)", "[1, 2, 30, 40]"), ("In CAM_FRONT, a bus", "[5, 6, 7, 8]")]


def _crowded_row(tmp_path, n: int = 30) -> dict:
    """A frame with ``n`` small objects 2 px apart (a car park), each a ref with a box and an annotation."""
    import numpy as np

    from workbench.builders.boxes import format_box

    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.jpg"), np.full((252, 448, 3), 90, np.uint8))
    objs, refs = [], []
    for i in range(n):
        x, y = 150 + (i % 8) * 14, 100 + (i // 8) * 12
        xyxy = [x, y, x + 12, y + 10]
        objs.append({"track_id": f"t{i}", "category": "car", "camera": "CAM_FRONT", "image_index": 0, "xyxy": xyxy,
                     "image_size": [448, 252]})
        refs.append(f"<ref>In CAM_FRONT, parked car {i}, one of a long row</ref>"
                    f"<box>{format_box(xyxy, (448, 252), 'qwen2-vl')}</box>")
    return {"id": "crowd", "mode": "multi_view", "images": ["images/a.jpg"], "image_sizes": [[448, 252]],
            "messages": [{"role": "user", "content": "CAM_FRONT: <image>\nWhat is there?"},
                         {"role": "assistant", "content": " ".join(refs)}], "referred_objects": objs}


def test_no_two_labels_overlap_on_a_crowded_frame(tmp_path):
    """30 boxes 2 px apart: every text rectangle drawn (caption, markers, legend entries) is inside the image
    and overlaps no other, each ref and annotation has a marker and a legend entry."""
    from workbench.builders.preview import layout_sample, place

    row = _crowded_row(tmp_path)
    img, rects = layout_sample(row, tmp_path, {"box_format": "qwen2-vl"})
    h, w = img.shape[:2]
    assert all(0 <= r.x1 < r.x2 <= w and 0 <= r.y1 < r.y2 <= h for r in rects)
    clashes = [(a, b) for i, a in enumerate(rects) for b in rects[i + 1:] if a.overlaps(b)]
    assert clashes == []
    on_image = [r for r in rects if r.y2 <= 448]
    in_legend = [r for r in rects if r.y1 >= 448]
    assert len(on_image) == 1 + 2 * 30 and len(in_legend) == 1 + 2 * 30  # caption/key line + a mark per box
    # a marker placed away from a full neighbourhood is still found, and a full image yields None
    from workbench.builders.preview import Rect

    assert place((10, 10), (0, 0, 5, 5), (40, 40), [Rect(0, 0, 30, 40)]) == Rect(30, 0, 40, 10)
    assert place((10, 10), (0, 0, 5, 5), (20, 20), [Rect(0, 0, 20, 20)]) is None


def test_preview_of_a_crowded_frame_renders(tmp_path):
    import json

    row = _crowded_row(tmp_path, n=12)
    (tmp_path / "train.jsonl").write_text(json.dumps(row) + "\n")
    (tmp_path / "config.yaml").write_text("instruct:\n  box_format: qwen2-vl\n")
    index = render_preview(tmp_path, n=1)
    img = cv2.imread(str(index.parent / "sample_000.png"))
    assert img.shape[1] == 448 * 448 // 252 and img.shape[0] > 448
