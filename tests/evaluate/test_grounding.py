"""Grounded-object parsing of answers and one-to-one matching on IoU (workbench.evaluate.grounding)."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.evaluate.grounding import (
    UNKNOWN_CAMERA,
    GroundedObject,
    SampleGeometry,
    hungarian_pairs,
    iou_matrix,
    match,
    parse_answer,
    prf,
    summarise,
)

#: A 3-view sample: originals 1600x900, written at 448x252, Qwen2.5-VL bounds 56²..448².
ROW = {"mode": "multi_view", "messages": [
    {"role": "user", "content": "CAM_FRONT: <image>\nCAM_FRONT_LEFT: <image>\nCAM_BACK: <image>\nDescribe."},
    {"role": "assistant", "content": ""}],
    "source_image_sizes": [[1600, 900]] * 3, "image_sizes": [[448, 252]] * 3, "referred_objects": []}
GEO = SampleGeometry.of_row(ROW, "qwen2.5-vl", 56 * 56, 448 * 448)


def test_geometry_of_rows():
    assert GEO.views == {"CAM_FRONT": 0, "CAM_FRONT_LEFT": 1, "CAM_BACK": 2}
    clip = {**ROW, "mode": "multi_frame", "messages": [{"role": "user", "content": "Frame 1: <image>\nFrame 2 "
                                                                                     "(current): <image>\n"}],
            "source_image_sizes": [[1600, 900]] * 2, "image_sizes": [[448, 252]] * 2,
            "referred_objects": [{"camera": "CAM_FRONT", "image_index": 1}]}
    g = SampleGeometry.of_row(clip, "qwen2-vl")
    assert g.image_of("CAM_FRONT") == 1 and g.image_of("CAM_BACK") == 1  # boxes are on the current frame


def test_parse_answer_objects_duplicates_and_malformed():
    text = ("Summary: 1. <ref>In CAM_FRONT, a car 14 m ahead</ref><box>[112, 63, 224, 126]</box>; "
            "2. <ref>In CAM_BACK, a truck</ref> <box>[0, 0, 448, 252]</box>; "
            "3. <ref>In CAM_FRONT_LEFT, a pedestrian</ref> (no box) and <ref>In CAM_FRONT_LEFT, a cyclist</ref>"
            "<box>[10, 10, 20, 30]</box>.\nElaboration:\nObject 1: spatial: <box>[112, 63, 224, 126]</box> in "
            "CAM_FRONT; again <ref>In CAM_FRONT, the car</ref><box>[112, 63, 224, 126]</box>; "
            "<ref>In CAM_BACK_RIGHT, a bus</ref><box>[1, 2, 3, 4]</box>")
    p = parse_answer(text, GEO)
    assert p.malformed == 0 and p.boxes == 6
    cams = [(o.camera, o.image_index) for o in p.objects]
    # The car named twice with one box is one object; the bare elaboration box is no object; the ref without
    # a box does not swallow the cyclist; a camera the sample has no image of is kept (it will match nothing).
    assert cams == [("CAM_FRONT", 0), ("CAM_BACK", 2), ("CAM_FRONT_LEFT", 1), ("CAM_BACK_RIGHT", None)]
    assert p.objects[0].xyxy == pytest.approx((400.0, 225.0, 800.0, 450.0))  # pixels on the 1600x900 original
    assert p.objects[2].ref == "In CAM_FRONT_LEFT, a cyclist"


@pytest.mark.parametrize("text,malformed,objects", [
    ("<ref>In CAM_FRONT, a car</ref><box>[12, 40]</box>", 1, 0),  # too few numbers
    ("<ref>In CAM_FRONT, a car</ref><box>(1,2),(3,4)</box>", 1, 0),  # another family's shape
    ("<ref>a car</ref><box>[1, 2, 3, 4]</box>", 1, 1),  # no camera in the ref
    ("<ref>In CAM_FRONT, a car</ref><box>[1, 2, 3, 4]", 1, 0),  # unclosed box
    ("<ref>In CAM_FRONT, a car<box>[1, 2, 3, 4]</box>", 1, 0),  # unclosed ref
    ("<box>[9, 2, 3, 4]</box>", 1, 0),  # inverted box
    ("no refs at all", 0, 0),
])
def test_malformed_answers(text, malformed, objects):
    p = parse_answer(text, GEO)
    assert (p.malformed, len(p.objects)) == (malformed, objects)
    if objects:
        assert p.objects[0].camera == UNKNOWN_CAMERA


def test_iou_matrix_values():
    a = [(0, 0, 10, 10), (0, 0, 10, 10)]
    b = [(0, 0, 10, 10), (5, 0, 15, 10), (20, 20, 30, 30)]
    np.testing.assert_allclose(iou_matrix(a, b), [[1.0, 50 / 150, 0.0]] * 2)
    assert iou_matrix([], b).shape == (0, 3)
    # Zero-area boxes (an object under one output unit): 1 with an identical box only.
    np.testing.assert_allclose(iou_matrix([(3, 2, 3, 4)], [(3, 2, 3, 4), (3, 2, 3, 5), (0, 0, 10, 10)]), [[1, 0, 0]])


def _obj(xyxy, cam="CAM_FRONT", idx=0) -> GroundedObject:
    return GroundedObject(cam, idx, tuple(float(v) for v in xyxy))


def test_hungarian_beats_greedy():
    # Reference X, Y; prediction A overlaps X best (0.82) but also Y (0.54); B overlaps only X (0.67).
    # Greedy by IoU takes A-X and leaves B with nothing >= 0.5: 1 match. The one-to-one optimum: A-Y, B-X.
    ref = [_obj((0, 0, 10, 10)), _obj((4, 0, 14, 10))]
    pred = [_obj((1, 0, 11, 10)), _obj((-2, 0, 8, 10))]
    iou = iou_matrix([p.xyxy for p in pred], [r.xyxy for r in ref])
    np.testing.assert_allclose(iou, [[90 / 110, 70 / 130], [80 / 120, 40 / 160]])
    greedy = np.unravel_index(iou.argmax(), iou.shape)
    assert greedy == (0, 0) and iou[1, 1] < 0.5  # what greedy would do
    pairs = hungarian_pairs(iou, 0.5)
    assert sorted((r, c) for r, c, _ in pairs) == [(0, 1), (1, 0)]
    m = match(pred, ref)
    assert m["CAM_FRONT"]["tp"] == 2


def test_more_pairs_win_over_more_iou():
    # Maximising total IoU alone ties here (1.0 either way); the count comes first.
    assert len(hungarian_pairs(np.array([[1.0, 0.5], [0.5, 0.0]]), 0.5)) == 2
    assert hungarian_pairs(np.array([[0.49]]), 0.5) == []


def test_match_is_per_camera_and_image():
    ref = [_obj((0, 0, 10, 10)), _obj((0, 0, 10, 10), "CAM_BACK", 2)]
    pred = [_obj((0, 0, 10, 10), "CAM_BACK", 2), _obj((0, 0, 10, 10), "CAM_BACK_RIGHT", None),
            _obj((0, 0, 10, 10), UNKNOWN_CAMERA, None)]
    m = match(pred, ref)
    assert m["CAM_FRONT"] == {"tp": 0, "predicted": 0, "reference": 1, "iou_sum": 0.0}
    assert m["CAM_BACK"]["tp"] == 1 and m["CAM_BACK_RIGHT"]["tp"] == 0 and m[UNKNOWN_CAMERA]["predicted"] == 1
    s = summarise([m, match([], [_obj((0, 0, 5, 5))])])
    o = s["overall"]
    assert (o["matched"], o["predicted"], o["reference"]) == (1, 3, 3)
    assert o["precision"] == pytest.approx(1 / 3) and o["recall"] == pytest.approx(1 / 3)
    assert s["per_camera"]["CAM_FRONT"]["recall"] == 0.0 and s["per_camera"]["CAM_BACK"]["f1"] == 1.0


def test_prf_zero_denominators():
    assert prf(0, 0, 0) == {"precision": 0.0, "recall": 0.0, "f1": 0.0}
    assert prf(1, 2, 4) == pytest.approx({"precision": 0.5, "recall": 0.25, "f1": 1 / 3})
