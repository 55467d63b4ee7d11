"""How the instruction builder writes images, and what each target VLM's processor makes of them.

Resize (``InstructConfig.resize_mode``)
---------------------------------------
* ``aspect`` (default): the aspect ratio is kept. The longest side becomes ``image_size`` and both sides are
  rounded to the target family's **patch multiple** (:data:`PATCH_MULTIPLE`: 28 px for Qwen2-VL / Qwen2.5-VL,
  whose 14-px patches are merged 2×2; 28 px for InternVL, 14-px patches with a 0.5 pixel shuffle; 14 px for
  Qwen-VL), so the processor feeds the file as written and the boxes rendered for it are exact. A 1600×900
  nuScenes frame becomes 448×252 (ratio 1.778, the source's 1.778). When snapping would change the ratio by
  more than 2 % (small ``image_size``), the exact longest-side size is written instead.
* ``square``: ``image_size`` × ``image_size`` (the aspect ratio is lost; kept as an option for models trained
  that way).
* ``longest``: longest side exactly ``image_size``, not rounded (the contrastive builder's mode).

Image tokens per family (:func:`image_tokens`, start/end markers included)
-------------------------------------------------------------------------
* ``qwen2-vl`` / ``qwen2.5-vl``: ``smart_resize`` of the file with ``min_pixels``/``max_pixels``, then
  (h/14 · w/14)/4 ``<|image_pad|>`` + ``<|vision_start|>``/``<|vision_end|>``.
* ``internvl``: the native (transformers) ``InternVLProcessor``: ``crop_to_patches`` on, 448-px tiles, the
  grid of at most ``internvl_max_tiles`` tiles whose aspect ratio is closest to the image's
  (``GotOcr2ImageProcessor.get_optimal_tiled_canvas``), plus a thumbnail tile when there is more than one;
  256 ``<IMG_CONTEXT>`` per tile + ``<img>``/``</img>``. A 448×252 file: 2×1 tiles + thumbnail = 770 tokens.
* ``qwen-vl``: 256 + 2 (a fixed 448² resize).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from workbench.builders.boxes import qwen_image_tokens
from workbench.errors import LogError
from workbench.fileio import write_bytes_atomic

#: Side multiple the processor of each box format's family works in (px).
PATCH_MULTIPLE = {"qwen-vl": 14, "qwen2-vl": 28, "qwen2.5-vl": 28, "internvl": 28}
#: Template names per box format: (LLaMA-Factory ``template``, ms-swift ``--template``); LLaMA-Factory 0.9.5
#: has no Qwen-VL (v1) template.
TEMPLATES = {"qwen-vl": (None, "qwen_vl"), "qwen2-vl": ("qwen2_vl", "qwen2_vl"),
             "qwen2.5-vl": ("qwen2_vl", "qwen2_5_vl"), "internvl": ("intern_vl", "internvl_hf")}
MAX_SNAP_ASPECT_ERROR = 0.02  # aspect mode snaps to the patch multiple only within this ratio change
INTERNVL_TILE = 448
INTERNVL_TILE_TOKENS = 256


def output_size(width: int, height: int, cfg: Any) -> tuple[int, int]:
    """(width, height) an image of this size is written at (``cfg``: ``image_size``, ``resize_mode`` and,
    for ``aspect``, ``box_format``; see the module docstring)."""
    if cfg.image_size == 0:
        return width, height
    if cfg.resize_mode == "square":
        return cfg.image_size, cfg.image_size
    s = cfg.image_size / max(width, height)
    if cfg.resize_mode == "longest":
        return max(1, round(width * s)), max(1, round(height * s))
    exact = max(1, round(width * s)), max(1, round(height * s))
    m = PATCH_MULTIPLE.get(getattr(cfg, "box_format", ""), 28)
    snapped = max(m, round(width * s / m) * m), max(m, round(height * s / m) * m)
    # Small targets cannot always be snapped without bending the ratio: then the exact size is written and
    # the processor's own rounding applies (the boxes follow it, see boxes.qwen25_pixels).
    return snapped if aspect_error(snapped, (width, height)) <= MAX_SNAP_ASPECT_ERROR else exact


def encode_resized(src: str, dst: Path, size: tuple[int, int], cfg: Any,
                   expect: tuple[int, int] | None = None) -> None:
    """Decode ``src``, resize to ``size`` = (w, h) (cv2 INTER_AREA when shrinking) and encode to ``dst``
    atomically. Raises LogError naming the file when it cannot be decoded or has an unexpected size.

    A JPEG at least twice the target on both sides is decoded at half resolution by libjpeg's DCT scaling
    (``IMREAD_REDUCED_COLOR_2``): about twice as fast, and the following area resize hides the difference."""
    import cv2

    reduce = (expect is not None and src.lower().endswith((".jpg", ".jpeg"))
              and size[0] * 2 <= expect[0] and size[1] * 2 <= expect[1])
    img = cv2.imread(src, cv2.IMREAD_REDUCED_COLOR_2 if reduce else cv2.IMREAD_COLOR)
    if img is None:
        raise LogError("cannot read or decode image", file=src)
    h, w = img.shape[:2]
    if expect is not None:
        want = (-(-expect[0] // 2), -(-expect[1] // 2)) if reduce else tuple(expect)
        if (w, h) != want:
            real = (w * 2, h * 2) if reduce else (w, h)
            raise LogError(f"image is about {real[0]}x{real[1]} but the log says {expect[0]}x{expect[1]}", file=src,
                           field="width/height")
    if (w, h) != tuple(size):
        interp = cv2.INTER_AREA if size[0] * size[1] < w * h else cv2.INTER_LINEAR
        img = cv2.resize(img, size, interpolation=interp)
    ext = dst.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality] if ext in (".jpg", ".jpeg") else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise LogError("cannot encode image", file=str(dst))
    write_bytes_atomic(dst, buf.tobytes())


def internvl_grid(width: int, height: int, max_tiles: int = 12, min_tiles: int = 1,
                  tile: int = INTERNVL_TILE) -> tuple[int, int]:
    """(columns, rows) of 448-px tiles the native InternVL image processor cuts an image into: the same rule as
    ``transformers``' ``get_optimal_tiled_canvas`` (closest aspect ratio; ties go to more tiles while the tiles
    cover less than twice the image's area)."""
    grids = sorted(((c, r) for c in range(1, max_tiles + 1) for r in range(1, max_tiles + 1)
                    if min_tiles <= c * r <= max_tiles), key=lambda g: g[0] * g[1])
    aspect = width / height
    area = width * height
    best, best_diff = (1, 1), float("inf")
    for g in grids:
        diff = abs(aspect - g[0] / g[1])
        if diff < best_diff:
            best, best_diff = g, diff
        elif diff == best_diff and area > 0.5 * tile * tile * g[0] * g[1]:
            best = g
    return best


def internvl_tiles(width: int, height: int, max_tiles: int = 12) -> int:
    """Tiles (thumbnail included) the native InternVL processor feeds for one image."""
    c, r = internvl_grid(width, height, max_tiles)
    return c * r + (1 if c * r > 1 else 0)


def image_tokens(size: tuple[int, int], cfg: Any) -> int:
    """Tokens one image file of ``size`` = (w, h) costs the target model, start/end markers included
    (module docstring; ``cfg``: ``box_format``, ``min_pixels``, ``max_pixels``, ``internvl_max_tiles``)."""
    if cfg.box_format in ("qwen2-vl", "qwen2.5-vl"):
        return qwen_image_tokens(size[1], size[0], cfg.min_pixels, cfg.max_pixels) + 2
    if cfg.box_format == "internvl":
        return INTERNVL_TILE_TOKENS * internvl_tiles(size[0], size[1], cfg.internvl_max_tiles) + 2
    return 256 + 2


def aspect_error(written: tuple[int, int], original: tuple[int, int]) -> float:
    """Relative difference of the written image's aspect ratio (w/h) from the original's."""
    a, b = written[0] / written[1], original[0] / original[1]
    return abs(a - b) / b
