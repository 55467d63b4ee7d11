"""The VLM family registry: its interface, each family's box text, geometry and token rules against hand-computed
values and transformers' own, and the tiny test models built by the families equal those of the test assets."""

from __future__ import annotations

import itertools
import re
from typing import get_args

import pytest

from workbench.errors import ConfigError
from workbench.models import vlm
from workbench.models.vlm import get_family, internvl, list_families, qwen2_vl, trainable_families

BOX = (400.0, 225.0, 800.0, 675.0)  # on a 1600x900 nuScenes image
SIZE = (1600, 900)
PIX = {"min_pixels": 56 * 56, "max_pixels": 448 * 448}


def test_registry_interface():
    assert list_families() == ["qwen2.5-vl", "qwen2-vl", "internvl", "qwen-vl"] == list(vlm.FAMILIES)
    assert trainable_families() == ["qwen2.5-vl", "qwen2-vl", "internvl"]
    for name in list_families():
        fam = get_family(name)
        assert isinstance(fam, vlm.VLMFamily) and fam.name == fam.box_format == name
        assert all(hasattr(fam, m) for m in vlm.MEMBERS)
    assert vlm.family_of_model_type("qwen2_5_vl") is get_family("qwen2.5-vl")
    assert vlm.family_of_model_type("llava") is None
    with pytest.raises(ConfigError, match=r"unknown box_format / VLM family 'llava'; expected one of \['qwen2.5-vl', "
                                          r"'qwen2-vl', 'internvl', 'qwen-vl'\]"):
        get_family("llava")
    with pytest.raises(ValueError):  # the box functions' callers catch ValueError
        get_family("llava")
    with pytest.raises(TypeError, match="lacks .*format_box"):
        vlm.register_family(type("Half", (), {"name": "half"})())
    with pytest.raises(ValueError, match="already registered"):
        vlm.register_family(get_family("internvl"))
    with pytest.raises(TypeError):
        vlm.FAMILIES["x"] = get_family("internvl")  # read-only: registration goes through register_family


def test_config_names_are_the_registrys():
    from workbench.builders.boxes import BOX_FORMATS
    from workbench.testing.tiny_vlm import BOX_FORMAT, RECIPE
    from workbench.train.vlm import FamilyName

    assert set(BOX_FORMATS) == set(list_families())  # InstructConfig.box_format
    assert set(get_args(FamilyName)) == set(trainable_families()) == set(BOX_FORMAT) == set(RECIPE)


def test_box_text_hand_computed():
    # 400/1600*1000 = 250, 225/900*1000 = 250, 800/1600*1000 = 500, 675/900*1000 = 750
    assert get_family("qwen-vl").format_box(BOX, SIZE) == "(250,250),(500,750)"
    assert get_family("qwen2-vl").format_box(BOX, SIZE) == "(250,250),(500,750)"
    assert get_family("internvl").format_box(BOX, SIZE) == "[[250, 250, 500, 750]]"
    assert get_family("internvl").format_point((800, 450), SIZE) == "[[500, 500]]"
    # Fed as a 448x252 file: x * 448/1600 = 0.28 x, y * 252/900 = 0.28 y.
    q25 = get_family("qwen2.5-vl")
    assert q25.format_box(BOX, SIZE, fed_size=(448, 252), **PIX) == "[112, 63, 224, 189]"
    assert q25.unformat_box((112, 63, 224, 189), SIZE, fed_size=(448, 252), **PIX) == pytest.approx(list(BOX))
    for name in list_families():  # each family's pattern reads its own text back
        fam = get_family(name)
        text = fam.format_box(BOX, SIZE, fed_size=(448, 252), **PIX)
        m = fam.box_pattern.fullmatch(text)
        assert m, (name, text)
        got = fam.unformat_box([float(v) for v in m.groups()], SIZE, fed_size=(448, 252), **PIX)
        assert got == pytest.approx(list(BOX), abs=1.8), name  # within one output unit
    assert q25.box_description(3136, 200704).endswith("(min_pixels 3136, max_pixels 200704)")


def test_written_geometry_before_and_after():
    """The simulator's 160x352 ego view at image_size 448: 204x448 was written before (exact ratio), the Qwen
    processor fed 196x448; now Qwen2/2.5-VL write 196x448, the tiling families keep the exact ratio."""
    q2, q25, ivl, qv1 = (get_family(n) for n in ("qwen2-vl", "qwen2.5-vl", "internvl", "qwen-vl"))
    b = (3136, 200704)
    assert q2.written_size(160, 352, 448, *b) == q25.written_size(160, 352, 448, *b) == (196, 448)
    assert ivl.written_size(160, 352, 448, *b) == qv1.written_size(160, 352, 448, *b) == (204, 448)
    for fam in (q2, q25, ivl, qv1):  # nuScenes and the synthetic logs: 448x252 for every family
        assert fam.written_size(1600, 900, 448, *b) == fam.written_size(320, 180, 448, *b) == (448, 252)
    # the pixel bounds move the Qwen size: 64x36 is under min_pixels (enlarged), 1024x576 over max_pixels
    assert q25.written_size(160, 90, 64, *b) == (84, 56)
    assert q25.written_size(320, 180, 1024, *b) == (588, 336)
    assert q25.written_size(320, 180, 112, 3136, 112 * 112) == (112, 56)  # the tiny VLM sets


def test_qwen_written_size_is_what_transformers_feeds():
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize as hf_smart_resize

    fam = get_family("qwen2.5-vl")
    sides = [16, 90, 160, 180, 352, 480, 640, 900, 1600, 3000]
    bounds = [(3136, 200704), (3136, 12544), (256 * 28 * 28, 1280 * 28 * 28)]
    for (w, h), s, (lo, hi) in itertools.product(itertools.product(sides, sides), (64, 112, 448, 1024), bounds):
        if max(w, h) / min(w, h) > 100:
            continue
        ww, wh = fam.written_size(w, h, s, lo, hi)
        assert ww % 28 == 0 and wh % 28 == 0, (w, h, s)
        assert hf_smart_resize(wh, ww, 28, lo, hi) == (wh, ww), (w, h, s, lo, hi)


def test_internvl_tiles_match_transformers():
    from transformers.models.got_ocr2.image_processing_got_ocr2 import get_optimal_tiled_canvas

    for w, h in itertools.product([28, 100, 204, 252, 448, 500, 900, 1600], repeat=2):
        for max_tiles in (1, 6, 12):
            assert internvl.grid(w, h, max_tiles) == get_optimal_tiled_canvas((h, w), (448, 448), 1, max_tiles)
    fam = get_family("internvl")
    kw = {"min_pixels": 0, "max_pixels": 0, "max_tiles": 12}
    assert fam.image_tokens((448, 252), **kw) == 256 * 3 + 2  # 2x1 tiles + thumbnail
    assert fam.image_tokens((204, 448), **kw) == 256 * 3 + 2  # 1x2 (0.455 is nearer 0.5 than 0.4)
    assert fam.image_tokens((196, 448), **kw) == 256 * 11 + 2  # what rounding to 28 would have cost: 2x5 + 1
    assert get_family("qwen2.5-vl").image_tokens((448, 252), min_pixels=3136, max_pixels=200704, max_tiles=12) == 146
    assert get_family("qwen-vl").image_tokens((448, 252), **kw) == 258


def test_processor_settings():
    assert get_family("internvl").processor_kwargs(False, 12) == {"crop_to_patches": False, "max_patches": 12}
    assert get_family("qwen2-vl").processor_kwargs(False, 12) == {}

    class Proc:
        class image_processor:  # noqa: N801 - the attribute name transformers uses
            size = {"shortest_edge": 1, "longest_edge": 2}

    fam = get_family("qwen2.5-vl")
    fam.set_pixel_bounds(Proc, 3136, 12544)
    assert Proc.image_processor.size == {"shortest_edge": 3136, "longest_edge": 12544}
    assert fam.pixel_bounds(Proc) == (3136, 12544)
    assert get_family("internvl").pixel_bounds(Proc) is None
    with pytest.raises(ConfigError, match="no pixel bounds"):
        get_family("internvl").set_pixel_bounds(Proc, 1, 2)
    assert get_family("qwen2.5-vl").boxes_in_resized_pixels and not get_family("qwen2-vl").boxes_in_resized_pixels
    with pytest.raises(ConfigError, match="no tiny test model"):
        get_family("qwen-vl").build_tiny("x", lambda *a, **k: None)


@pytest.mark.parametrize("name", trainable_families())
def test_tiny_model_of_the_family(name, tmp_path):
    """The family's tiny model is deterministic for a seed, its chat template renders an image part as the
    family's placeholder, and its class and module layout are the family's."""
    import torch

    from workbench.testing import tiny_models

    fam = get_family(name)
    model, proc = fam.build_tiny(tmp_path / "fam", tiny_models.build_tiny_tokenizer, 3, 56 * 56, 112 * 112,
                                 init_std=0.25)
    ref_model, ref_proc = fam.build_tiny(tmp_path / "again", tiny_models.build_tiny_tokenizer, 3, 56 * 56,
                                         112 * 112, init_std=0.25)
    assert type(model).__name__ == fam.model_class and model.config.model_type in fam.model_types
    assert type(proc) is type(ref_proc) and proc.chat_template == ref_proc.chat_template
    ours, theirs = model.state_dict(), ref_model.state_dict()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    msgs = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "hi"}]}]
    text = proc.apply_chat_template(msgs, tokenize=False)
    assert fam.image_placeholder + "hi" in text and fam.turn_end in text
    assert proc.apply_chat_template(msgs, tokenize=False, add_generation_prompt=True).endswith(fam.assistant_header)
    names = [n for n, _ in model.named_parameters()]
    for prefix in (fam.vision, fam.projector, fam.language):  # the recipe freezes and targets these
        assert any(re.match(re.escape(prefix) + r"\.", n) for n in names), prefix


def test_family_modules_import_nothing_of_their_package():
    """The registry imports the family modules; they import no sibling, so the package has no cycle."""
    import ast
    from pathlib import Path

    for mod in (qwen2_vl, internvl):
        tree = ast.parse(Path(mod.__file__).read_text())
        names = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
        names += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [n for n in names if n.startswith("workbench.models")], mod.__name__
