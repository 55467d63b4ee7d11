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
    assert img.shape == (448, 3 * 796, 3)  # three 448x252 views side by side, each shown 448 px high
    page = index.read_text()
    assert "ep000/000000" in page and "class='ref'" in page and box_format in page
    # The refs are listed beside the image, numbered like the red labels, with their box text.
    listing = re.search(r"<div class='row'><img src='sample_000.png'><div class='refs'>.*?<ol>(.*?)</ol>", page).group(1)
    assert "<li>In CAM_FRONT, a car" in listing and f"<code>{text}</code>" in listing
    # Captions and labels sit on filled backgrounds: the camera caption's box is black, not the image.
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
