"""parse_box is the inverse of format_box for every box format: text round trips exactly, pixels within half
a quantisation step; other shapes are rejected."""

from __future__ import annotations

import itertools

import pytest

from workbench.builders.boxes import (
    BOX_FORMATS,
    format_box,
    parse_box,
    parse_box_text,
    smart_resize,
    unformat_box,
)

# (original size, size of the file fed to the processor): nuScenes 1600x900 written at 448x252, a native
# 320x180 log written at 448x252 (upscaled), an image kept as is, a portrait one.
SIZES = [((1600, 900), (448, 252)), ((320, 180), (448, 252)), ((1600, 900), None), ((480, 640), (336, 448))]
#: Boxes as fractions of the image: the whole image, a quarter, a small far object, a sliver under one unit.
BOXES = [(0.0, 0.0, 1.0, 1.0), (0.25, 0.25, 0.5, 0.75), (0.4125, 0.4617, 0.5731, 0.5633), (0.3, 0.2, 0.3004, 0.2003)]
PIX = {"min_pixels": 56 * 56, "max_pixels": 448 * 448}


def _step(box_format: str, size: tuple[int, int], fed: tuple[int, int] | None) -> tuple[float, float]:
    """Pixels on the original image per unit of the format's coordinates (x, y)."""
    if box_format != "qwen2.5-vl":
        return size[0] / 1000, size[1] / 1000
    fw, fh = fed or size
    rh, rw = smart_resize(fh, fw, 28, PIX["min_pixels"], PIX["max_pixels"])
    return size[0] / rw, size[1] / rh


@pytest.mark.parametrize("box_format", BOX_FORMATS)
def test_round_trip_every_format(box_format):
    for (size, fed), box in itertools.product(SIZES, BOXES):
        box = tuple(v * size[i % 2] for i, v in enumerate(box))
        text = format_box(box, size, box_format, fed_size=fed, **PIX)
        back = parse_box(text, size, box_format, fed_size=fed, **PIX)
        assert back is not None, text
        assert format_box(back, size, box_format, fed_size=fed, **PIX) == text  # the text comes back exactly
        sx, sy = _step(box_format, size, fed)
        for i, (a, b) in enumerate(zip(box, back)):
            assert abs(a - b) <= (sx if i % 2 == 0 else sy) / 2 + 1e-9, (box_format, size, fed, box, back)


def test_hand_computed_inverse():
    # 0-1000 on 1600x900: 250 -> 400 px, 750 -> 675 px.
    assert parse_box("(250,250),(500,750)", (1600, 900), "qwen2-vl") == [400.0, 225.0, 800.0, 675.0]
    assert parse_box("[[250, 250, 500, 750]]", (1600, 900), "internvl") == [400.0, 225.0, 800.0, 675.0]
    # Qwen2.5-VL pixels on the 448x252 resize of a 1600x900 image: x * 1600/448, y * 900/252.
    got = parse_box("[112, 63, 224, 126]", (1600, 900), "qwen2.5-vl", fed_size=(448, 252), **PIX)
    assert got == pytest.approx([400.0, 225.0, 800.0, 450.0])
    assert unformat_box((112, 63, 224, 126), (1600, 900), "qwen2.5-vl", fed_size=(448, 252), **PIX) == got


def test_shapes_are_strict_but_spacing_is_not():
    assert parse_box_text(" ( 1 , 2 ) , ( 3.5 , 4 ) ", "qwen2-vl") == (1.0, 2.0, 3.5, 4.0)
    assert parse_box_text("[1,2,3,4]", "qwen2.5-vl") == (1.0, 2.0, 3.0, 4.0)
    assert parse_box_text("[ [1, 2, 3, 4] ]", "internvl") == (1.0, 2.0, 3.0, 4.0)
    # A zero-width box is what format_box writes for an object under one unit: kept.
    assert parse_box_text("[3, 2, 3, 4]", "qwen2.5-vl") == (3.0, 2.0, 3.0, 4.0)
    # Another family's shape, a point, too few / many numbers, words, an inverted box: malformed.
    for text, fmt in [("[1, 2, 3, 4]", "qwen2-vl"), ("(1,2),(3,4)", "qwen2.5-vl"), ("[1, 2, 3, 4]", "internvl"),
                      ("[[1, 2, 3, 4]]", "qwen2.5-vl"), ("(1,2)", "qwen-vl"), ("[1, 2, 3]", "qwen2.5-vl"),
                      ("[1, 2, 3, 4, 5]", "qwen2.5-vl"), ("[a, 2, 3, 4]", "qwen2.5-vl"), ("", "qwen2.5-vl"),
                      ("[5, 2, 3, 4]", "qwen2.5-vl"), ("(1,5),(3,4)", "qwen-vl")]:
        assert parse_box_text(text, fmt) is None, (text, fmt)
        assert parse_box(text, (100, 100), fmt) is None
    with pytest.raises(ValueError, match="unknown box_format"):
        parse_box_text("[1, 2, 3, 4]", "florence")
