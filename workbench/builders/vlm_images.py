"""How the instruction builder writes images, and what each target VLM's processor makes of them.

Resize (``InstructConfig.resize_mode``)
---------------------------------------
* ``aspect`` (default): the target family's own geometry
  (:meth:`~workbench.models.vlm.VLMFamily.written_size`), so the file written is the image its processor
  works on and the boxes rendered for it are exact. Qwen2-VL / Qwen2.5-VL: the aspect-kept size with the
  longest side ``image_size``, then the processor's ``smart_resize`` (sides multiples of 28, total pixels in
  ``[min_pixels, max_pixels]``): the processor feeds the file unchanged. InternVL and Qwen-VL, whose
  processors stretch every image to fixed tiles: longest side ``image_size`` and the source's aspect ratio to
  the pixel, sides not rounded (the ratio picks InternVL's tile grid). A 1600×900 nuScenes frame becomes
  448×252 for every family (ratio 1.778, the source's 1.778); the simulator's ego views (highway and merge
  160×530, roundabout and intersection 630×530) become 140×448 and 448×364 for Qwen2/2.5-VL (ratios 0.3125
  for 0.3019 and 1.231 for 1.189: what the processor would feed anyway; ``aspect_error_max`` in
  ``stats.json`` reports it) and 135×448 and 448×377 for InternVL.
* ``square``: ``image_size`` × ``image_size`` (the aspect ratio is lost; kept as an option for models trained
  that way).
* ``longest``: longest side exactly ``image_size``, not rounded (the contrastive builder's mode).

Image tokens (:func:`image_tokens`, start/end markers included) are the family's rule for the written file
(:meth:`~workbench.models.vlm.VLMFamily.image_tokens`): Qwen2/2.5-VL (h/14 · w/14)/4 + 2; InternVL 256 per
448-px tile of its tiling (at most ``internvl_max_tiles``, a thumbnail when more than one) + 2; Qwen-VL 258.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from workbench.errors import LogError
from workbench.fileio import write_bytes_atomic
from workbench.models.vlm import get_family


def output_size(width: int, height: int, cfg: Any) -> tuple[int, int]:
    """(width, height) an image of this size is written at (``cfg``: ``image_size``, ``resize_mode`` and,
    for ``aspect``, ``box_format``, ``min_pixels``, ``max_pixels``; see the module docstring)."""
    if cfg.image_size == 0:
        return width, height
    if cfg.resize_mode == "square":
        return cfg.image_size, cfg.image_size
    if cfg.resize_mode == "longest":
        s = cfg.image_size / max(width, height)
        return max(1, round(width * s)), max(1, round(height * s))
    return get_family(cfg.box_format).written_size(width, height, cfg.image_size, cfg.min_pixels, cfg.max_pixels)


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


def image_tokens(size: tuple[int, int], cfg: Any) -> int:
    """Tokens one image file of ``size`` = (w, h) costs the target model, start/end markers included
    (module docstring; ``cfg``: ``box_format``, ``min_pixels``, ``max_pixels``, ``internvl_max_tiles``)."""
    return get_family(cfg.box_format).image_tokens(tuple(size), min_pixels=cfg.min_pixels, max_pixels=cfg.max_pixels,
                                                   max_tiles=cfg.internvl_max_tiles)


def aspect_error(written: tuple[int, int], original: tuple[int, int]) -> float:
    """Relative difference of the written image's aspect ratio (w/h) from the original's."""
    a, b = written[0] / written[1], original[0] / original[1]
    return abs(a - b) / b
