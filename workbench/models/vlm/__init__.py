"""VLM families, one module each, found through one registry.

A *family* is everything the workbench knows about one line of vision-language models: the box text its
grounding is written in, the image geometry its processor works in, its chat layout, processor and
generation settings, its transformers class and module layout, and its tiny random-weight test model. The
builders (box text, written image sizes, token counts, the dataset card), training, evaluation, export and
the test assets ask :func:`get_family` instead of branching on names.

====================  ============================================================================
module                families (``name`` = ``box_format`` = ``model.family``)
====================  ============================================================================
:mod:`.qwen2_vl`      ``qwen2.5-vl``, ``qwen2-vl``; ``qwen-vl`` (v1: a box format for ms-swift, not
                      trained here)
:mod:`.internvl`      ``internvl`` (native ``-hf`` checkpoints)
====================  ============================================================================

Members every family provides (:class:`VLMFamily`, checked by :func:`register_family`):

* identity: ``name``, ``box_format``, ``hub_model`` (the public checkpoint the dataset card names),
  ``lf_template`` / ``swift_template`` (LLaMA-Factory's, None without one; ms-swift's), ``lf_options`` (extra
  LLaMA-Factory lines the card's command needs);
* box text: ``box_pattern`` (the text inside ``<box>…</box>``, whole-string), ``format_box``,
  ``format_point``, ``unformat_box`` (keyword ``fed_size`` / ``min_pixels`` / ``max_pixels``: the frame the
  coordinates live in, used by families whose boxes are in resized pixels), ``box_description`` (card text);
* geometry: ``patch_multiple`` (side multiple of what the vision tower is fed), ``native_resolution`` (the
  processor feeds the file at its own size, Qwen2/2.5-VL; else it resamples every image to fixed tiles),
  ``written_size`` (the size a source image is written at in ``aspect`` mode: a size the processor keeps,
  sides on the patch multiple, for a native-resolution family; the source's exact aspect ratio for a tiling
  one, whose grid the ratio picks), ``geometry_description`` (card text), ``image_tokens``;
* processor: ``has_pixel_bounds`` (min/max pixels), ``boxes_in_resized_pixels`` (boxes depend on those
  bounds), ``set_pixel_bounds`` / ``pixel_bounds``, ``processor_kwargs`` (per-call settings),
  ``image_wrap_tokens``, ``image_placeholder`` (what the chat template renders per image part);
* chat and generation: ``turn_end``, ``assistant_header``, ``generation`` (``generate()`` keywords);
* model: ``model_class`` (None: not trainable here), ``model_types``, ``vision``, ``projector``,
  ``language`` (module prefixes: frozen tower, optional projector, the LoRA targets);
* ``build_tiny(out_dir, make_tokenizer, seed, min_pixels, max_pixels, init_std)``: the tiny test model.

Family modules import nothing of this package (it imports them), so they depend on each other only through
this registry and the layering stays acyclic.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

from workbench.errors import ConfigError
from workbench.models.vlm.internvl import INTERNVL
from workbench.models.vlm.qwen2_vl import QWEN2_5_VL, QWEN2_VL, QWEN_VL


@runtime_checkable
class VLMFamily(Protocol):
    """What every VLM family provides (module docstring)."""

    name: str
    box_format: str
    hub_model: str
    lf_template: str | None
    swift_template: str
    lf_options: tuple[str, ...]
    model_class: str | None
    model_types: tuple[str, ...]
    vision: str
    projector: str
    language: str
    patch_multiple: int
    native_resolution: bool
    has_pixel_bounds: bool
    boxes_in_resized_pixels: bool
    image_wrap_tokens: int
    image_placeholder: str
    turn_end: str
    assistant_header: str
    generation: dict
    box_pattern: re.Pattern

    def format_box(self, xyxy: Sequence[float], size: tuple[int, int], **frame: Any) -> str: ...

    def format_point(self, xy: Sequence[float], size: tuple[int, int], **frame: Any) -> str: ...

    def unformat_box(self, coords: Sequence[float], size: tuple[int, int], **frame: Any) -> list[float]: ...

    def box_description(self, min_pixels: int, max_pixels: int) -> str: ...

    def written_size(self, width: int, height: int, image_size: int, min_pixels: int,
                     max_pixels: int) -> tuple[int, int]: ...

    def geometry_description(self, image_size: int, min_pixels: int, max_pixels: int,
                             written: set[tuple[int, int]]) -> str: ...

    def image_tokens(self, size: tuple[int, int], *, min_pixels: int, max_pixels: int, max_tiles: int) -> int: ...

    def processor_kwargs(self, crop_to_patches: bool, max_patches: int) -> dict: ...

    def set_pixel_bounds(self, processor: Any, min_pixels: int, max_pixels: int) -> None: ...

    def pixel_bounds(self, processor: Any) -> tuple[int, int] | None: ...

    def build_tiny(self, out_dir: str | Path, make_tokenizer: Callable[..., Any], seed: int = 0,
                   min_pixels: int = ..., max_pixels: int = ..., init_std: float | None = None) -> tuple[Any, Any]: ...


#: The member names of :class:`VLMFamily` (data and methods), what :func:`register_family` checks.
MEMBERS: tuple[str, ...] = tuple(sorted({*VLMFamily.__annotations__, *(
    k for k, v in vars(VLMFamily).items() if callable(v) and not k.startswith("_"))}))


class UnknownFamily(ConfigError, ValueError):
    """A name that is no registered family (a ConfigError for the CLI, a ValueError for callers of the box
    functions)."""


_FAMILIES: dict[str, VLMFamily] = {}
#: name -> family, read-only (register through :func:`register_family`).
FAMILIES = MappingProxyType(_FAMILIES)


def register_family(family: VLMFamily, *, replace: bool = False) -> VLMFamily:
    """Add ``family`` under its ``name``; a name already taken is an error unless ``replace``."""
    missing = [m for m in MEMBERS if not hasattr(family, m)]
    if missing:
        raise TypeError(f"{family!r} is not a VLMFamily: it lacks {missing}")
    if family.name in _FAMILIES and not replace:
        raise ValueError(f"VLM family {family.name!r} is already registered")
    _FAMILIES[family.name] = family
    return family


def list_families() -> list[str]:
    """Names of every registered family, in registration order."""
    return list(_FAMILIES)


def trainable_families() -> list[str]:
    """Names of the families the VLM recipe trains (those with a transformers class)."""
    return [n for n, f in _FAMILIES.items() if f.model_class]


def get_family(name: str) -> VLMFamily:
    """The family called ``name`` (also its ``box_format``); :class:`UnknownFamily` names the known ones."""
    try:
        return _FAMILIES[name]
    except (KeyError, TypeError):
        raise UnknownFamily(f"unknown box_format / VLM family {name!r}; expected one of {list_families()}") from None


def family_of_model_type(model_type: str | None) -> VLMFamily | None:
    """The family whose checkpoints have ``config.json`` ``model_type``, if any."""
    return next((f for f in _FAMILIES.values() if model_type in f.model_types), None)


for _f in (QWEN2_5_VL, QWEN2_VL, INTERNVL, QWEN_VL):
    register_family(_f)
