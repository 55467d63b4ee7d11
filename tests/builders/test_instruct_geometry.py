"""Images are written at the target family's own geometry: on a simulator log (the 160x530 ego view the sim
writes on the highway) and synthetic camera logs, each written image is what the family's processor feeds, the
boxes are in its coordinates and inside the image, and the dataset card says what was done."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from PIL import Image

from workbench.builders.boxes import REF_BOX_RE, parse_box
from workbench.builders.instruct import InstructConfig, build_instruct, iter_rows
from workbench.logs.spec import adhoc_spec
from workbench.models.vlm import get_family, internvl
from workbench.testing.camera_logs import make_synthetic_log

FAMILIES = ["qwen2.5-vl", "qwen2-vl", "internvl"]


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    """One short highway episode from the simulator (default ego view: 160x530 images)."""
    from workbench.sim.highway import SimConfig
    from workbench.sim.recorder import CollectConfig, collect

    out = tmp_path_factory.mktemp("sim") / "log"
    summary = collect(CollectConfig(scenarios=["highway"], episodes=1, seed=3, sim=SimConfig(steps=8)), out, workers=1,
                      progress=False)
    assert summary["written"] == 1 and summary["frames"] == 8
    return out


@pytest.fixture(scope="module")
def small_camera_log(tmp_path_factory) -> Path:
    """160x90 synthetic camera frames (written at image_size=64: under the Qwen processor's min_pixels)."""
    return make_synthetic_log(tmp_path_factory.mktemp("cam") / "log", n_episodes=1, n_frames=2, width=160, height=90)


def _processor_size(family: str, path: Path, cfg: InstructConfig) -> tuple[int, int]:
    """(width, height) the tiny test model's image processor resizes the file to (Qwen2/2.5-VL: its
    ``Qwen2VLImageProcessor`` with the build's pixel bounds; the grid it returns is in 14-px patches)."""
    from transformers import Qwen2VLImageProcessor

    proc = Qwen2VLImageProcessor(size={"shortest_edge": cfg.min_pixels, "longest_edge": cfg.max_pixels},
                                 patch_size=14, merge_size=2, temporal_patch_size=2)
    with Image.open(path) as im:
        _, gh, gw = proc(images=[im.convert("RGB")], return_tensors="np")["image_grid_thw"][0]
    return int(gw) * 14, int(gh) * 14


def check_geometry(out: Path, cfg: InstructConfig) -> list[dict]:
    """Every written image: on the family's patch multiple and kept by its processor (Qwen2/2.5-VL), or the
    source's aspect ratio with the tile count the builder counted (InternVL); every box inside its image."""
    from transformers import GotOcr2ImageProcessor
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

    fam = get_family(cfg.box_format)
    rows = [r for split in json.loads((out / "stats.json").read_text())["samples"] for r in iter_rows(out, split)]
    assert rows
    tiler = GotOcr2ImageProcessor(size={"height": internvl.TINY_TILE_PX, "width": internvl.TINY_TILE_PX},
                                  crop_to_patches=True, max_patches=cfg.internvl_max_tiles)
    for r in rows:
        for rel, (w, h), (sw, sh) in zip(r["images"], r["image_sizes"], r["source_image_sizes"], strict=True):
            with Image.open(out / rel) as im:
                assert im.size == (w, h), rel
                rgb = im.convert("RGB")
            if fam.native_resolution:
                assert w % fam.patch_multiple == 0 and h % fam.patch_multiple == 0, (rel, w, h)
                assert smart_resize(h, w, 28, cfg.min_pixels, cfg.max_pixels) == (h, w)
                assert _processor_size(cfg.box_format, out / rel, cfg) == (w, h)  # fed exactly as written
            else:  # stretched to tiles by the processor: the ratio is what counts, kept to the pixel
                s = max(w, h) / max(sw, sh)
                assert abs(w - sw * s) <= 0.5 and abs(h - sh * s) <= 0.5
                tiles = tiler(images=[rgb], return_tensors="np")["pixel_values"].shape[0]
                assert tiles == internvl.tiles(w, h, cfg.internvl_max_tiles, tile=internvl.TINY_TILE_PX)
        for o in r["referred_objects"]:  # the model-agnostic box on its original, scaled into the written image
            w, h = r["image_sizes"][o["image_index"]]
            ow, oh = o["image_size"]
            x1, y1, x2, y2 = o["xyxy"]
            assert 0 <= x1 * w / ow < x2 * w / ow <= w + 0.5 and 0 <= y1 * h / oh < y2 * h / oh <= h + 0.5
        n_img = len(r["images"]) - 1 if r["mode"] == "multi_frame" else 0
        w, h = r["image_sizes"][n_img]
        for m in REF_BOX_RE.finditer(r["messages"][-1]["content"]):  # the text's boxes, read back on the file
            x1, y1, x2, y2 = parse_box(m.group(2), (w, h), cfg.box_format, fed_size=(w, h),
                                       min_pixels=cfg.min_pixels, max_pixels=cfg.max_pixels)
            assert -0.5 <= x1 <= x2 <= w + 0.5 and -0.5 <= y1 <= y2 <= h + 0.5, m.group(0)
    return rows


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("mode", ["multi_frame", "multi_view"])
def test_sim_images_are_written_at_the_familys_geometry(sim_log, tmp_path, family, mode):
    spec = adhoc_spec("native", str(sim_log), overrides=["split.mode=fraction", "split.val_fraction=0"])
    cfg = InstructConfig(mode=mode, box_format=family, max_empty_share=1.0)
    build_instruct(spec, tmp_path / "out", cfg, progress=False)
    rows = check_geometry(tmp_path / "out", cfg)
    sizes = {tuple(s) for r in rows for s in r["image_sizes"]}
    # 160x530 at 448: 135.2 px wide. Qwen's processor feeds 140 (5 x 28): written so; InternVL keeps the ratio.
    assert sizes == ({(140, 448)} if family != "internvl" else {(135, 448)})
    assert any(r["referred_objects"] for r in rows)  # the check above saw boxes
    card = (tmp_path / "out" / "README.md").read_text()
    if family == "internvl":
        assert "aspect ratio kept to the pixel (sides not rounded: the InternVL processor stretches" in card
    else:
        assert "longest side 448 px rounded to the model family's patch multiple, aspect ratio kept, `.jpg`" in card
        stats = json.loads((tmp_path / "out" / "stats.json").read_text())
        assert stats["aspect_error_max"] == pytest.approx((140 / 448) / (160 / 530) - 1, abs=1e-4)  # 3.52 %, said


@pytest.mark.parametrize("family", ["qwen2.5-vl", "internvl"])
def test_pixel_bounds_decide_the_qwen_size(small_camera_log, tmp_path, family):
    """64x36 is under Qwen's min_pixels (3136): its processor enlarges it to 84x56, so that is written, and the
    card says so; InternVL has no bounds and writes 64x36."""
    spec = adhoc_spec("native", str(small_camera_log), overrides=["split.mode=fraction", "split.val_fraction=0"])
    cfg = InstructConfig(box_format=family, image_size=64, max_empty_share=1.0)
    build_instruct(spec, tmp_path / "out", cfg, progress=False)
    rows = check_geometry(tmp_path / "out", cfg)
    sizes = {tuple(s) for r in rows for s in r["image_sizes"]}
    assert sizes == ({(84, 56)} if family == "qwen2.5-vl" else {(64, 36)})
    card = (tmp_path / "out" / "README.md").read_text()
    assert ("written at 84×56, the size the processor feeds" in card) == (family == "qwen2.5-vl")
