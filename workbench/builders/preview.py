"""``workbench preview DIR``: draw a built instruction set's boxes and refs on its images (HTML + PNGs).

For each previewed sample one PNG shows its images side by side, each scaled to 448 px high, with

* **green** boxes: the ``referred_objects`` field (``objects`` in builds before it was renamed; pixel boxes on
  the original image, scaled to the shown image), marked ``a``, ``b``, …;
* **red** boxes: every ``<ref>…</ref><box>…</box>`` in the messages, decoded back from the text with the
  build's ``box_format`` (and Qwen2.5-VL min/max pixels) by :func:`workbench.builders.boxes.parse_box`, the
  parser ``workbench eval vlm`` scores with (a box text it rejects is not drawn), marked with the ref's
  number in the dialogue (first mention order, as in the HTML list).

Only a small marker (the number or letter, white on the box's colour with a black rim, legible on any image)
sits at each box; the words go into a **legend** below the images, one entry per marker, wrapped into
columns. Markers are placed by :func:`place`: the first free spot of a few next to the box, else the nearest
free spot on the image with a thin leader line to the box, so no text box covers another however close the
boxes are (:func:`layout_sample` returns every text rectangle it drew; tests/builders/test_preview.py checks
them). A red box sitting on its green box means the text says what the annotation says.

``index.html`` shows each sample's PNG with its numbered refs (text + box) listed beside it and its
dialogue below (refs highlighted). Samples are picked evenly over the split, so the same build always
previews the same samples.
"""

from __future__ import annotations

import html
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from workbench.builders.boxes import REF_BOX_RE, parse_box
from workbench.errors import ConfigError

_GREEN, _RED = (20, 160, 20), (215, 30, 30)  # RGB, dark enough for white text
_BLACK, _WHITE = (0, 0, 0), (255, 255, 255)
TILE_H = 448  # every image is shown this high
_MARK_SCALE, _TEXT_SCALE, _THICK = 0.45, 0.45, 1
LEGEND_COL_W = 396  # px per legend column: two beside one 448-px-high 16:9 image
_PAD = 4


@dataclass(frozen=True)
class Rect:
    """A drawn text rectangle, pixels ``[x1, x2) × [y1, y2)`` of the preview."""

    x1: int
    y1: int
    x2: int
    y2: int

    def overlaps(self, o: Rect) -> bool:
        return self.x1 < o.x2 and o.x1 < self.x2 and self.y1 < o.y2 and o.y1 < self.y2

    def shifted(self, dx: int, dy: int) -> Rect:
        return Rect(self.x1 + dx, self.y1 + dy, self.x2 + dx, self.y2 + dy)


@dataclass(frozen=True)
class Mark:
    """One box to draw: its key (``1`` for a ref, ``a`` for an annotation), colour, box on the shown tile and
    its legend text."""

    key: str
    colour: tuple[int, int, int]
    xyxy: tuple[float, float, float, float]
    text: str


def _build_config(data_dir: Path) -> dict:
    p = data_dir / "config.yaml"
    if not p.exists():
        raise ConfigError(f"{data_dir} has no config.yaml: not a `workbench build instruct` output")
    cfg = yaml.safe_load(p.read_text()) or {}
    return cfg.get("instruct", cfg)


def _text_size(text: str, scale: float) -> tuple[int, int]:
    """(width, height) of ``text`` drawn in a filled box (padding included)."""
    import cv2

    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, _THICK)
    return tw + 6, th + base + 5


def _draw_tag(img: np.ndarray, r: Rect, text: str, bg: tuple[int, int, int], scale: float = _MARK_SCALE) -> None:
    """``text`` on a filled ``bg`` box with a black rim, white or black text, whichever contrasts."""
    import cv2

    cv2.rectangle(img, (r.x1, r.y1), (r.x2 - 1, r.y2 - 1), bg, -1)
    cv2.rectangle(img, (r.x1, r.y1), (r.x2 - 1, r.y2 - 1), _BLACK, 1)
    (_, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, _THICK)
    fg = _BLACK if sum(bg) > 382 else _WHITE
    cv2.putText(img, text, (r.x1 + 3, r.y1 + 2 + th), cv2.FONT_HERSHEY_SIMPLEX, scale, fg, _THICK, cv2.LINE_AA)


def place(size: tuple[int, int], xyxy: tuple[float, float, float, float], bounds: tuple[int, int],
          taken: list[Rect], below: bool = False) -> Rect | None:
    """Where a marker of ``size`` = (w, h) goes for box ``xyxy`` on an image of ``bounds`` = (w, h): the first
    free one of the spots at the box's corners (above it for refs, below with ``below`` for annotations, so
    the two marks of one object sit apart), else the free spot nearest the box corner (None: the image is
    full). Free: inside the image and overlapping no rectangle in ``taken``."""
    w, h = size
    bw, bh = bounds
    x1, y1, x2, y2 = (int(round(v)) for v in xyxy)
    if below:
        spots = [(x1, y2 + 1), (x2 - w, y2 + 1), (x1 - w - 1, y2 - h), (x2 + 1, y2 - h), (x1, y2 - h)]
    else:
        spots = [(x1, y1 - h - 1), (x2 - w, y1 - h - 1), (x1 - w - 1, y1), (x2 + 1, y1), (x1, y1)]

    def free(x: int, y: int) -> Rect | None:
        r = Rect(x, y, x + w, y + h)
        ok = 0 <= x and 0 <= y and x + w <= bw and y + h <= bh and not any(r.overlaps(t) for t in taken)
        return r if ok else None

    for x, y in spots:
        x, y = min(max(0, x), bw - w), min(max(0, y), bh - h)  # a box at the edge keeps its mark inside
        if (r := free(x, y)) is not None:
            return r
    ax, ay = spots[0]
    step = max(2, h // 3)
    grid = [(x, y) for y in range(0, bh - h + 1, step) for x in range(0, bw - w + 1, step)]
    for x, y in sorted(grid, key=lambda p: (p[0] - ax) ** 2 + (p[1] - ay) ** 2):
        if (r := free(x, y)) is not None:
            return r
    return None


def _leader(img: np.ndarray, r: Rect, xyxy: tuple[float, float, float, float], colour: tuple[int, int, int]) -> None:
    """A thin line from a marker placed away from its box to the box's nearest point."""
    import cv2

    x1, y1, x2, y2 = xyxy
    cx, cy = (r.x1 + r.x2) / 2, (r.y1 + r.y2) / 2
    px, py = min(max(cx, x1), x2), min(max(cy, y1), y2)  # nearest point of the box to the marker
    mx, my = min(max(px, r.x1), r.x2 - 1), min(max(py, r.y1), r.y2 - 1)  # ...and of the marker to it
    if abs(mx - px) + abs(my - py) > 3:
        cv2.line(img, (int(mx), int(my)), (int(round(px)), int(round(py))), colour, 1, cv2.LINE_AA)


def _short(track_id: str) -> str:
    """nuScenes instance tokens are 32 hex digits: the first 6 are enough to tell objects apart in a picture."""
    return track_id if len(track_id) <= 10 else track_id[:6] + ".."


def _letters(i: int) -> str:
    """0 -> a, 25 -> z, 26 -> aa, …"""
    s = ""
    i += 1
    while i:
        i, r = divmod(i - 1, 26)
        s = chr(97 + r) + s
    return s


def _refs(row: dict) -> list[tuple[str, str]]:
    """(ref text, box text) of every ``<ref>…</ref><box>…</box>`` in the dialogue, first mention only (a
    DriveLM dialogue names one object many times), numbered in this order in the PNG and the HTML."""
    found = [(m.group(1), m.group(2)) for x in row["messages"] if x["role"] != "system"
             for m in REF_BOX_RE.finditer(x["content"])]
    return list(dict.fromkeys(found))


def _tile_marks(row: dict, k: int, cam: str | None, cfg: dict, scale: float) -> list[Mark]:
    """The marks of image ``k`` (shown at ``scale`` times its written size): refs first, then annotations."""
    w, h = row["image_sizes"][k]
    marks = []
    for n_ref, (ref, box) in enumerate(_refs(row), 1):
        m = re.match(r"In (\S+?),\s*(.*)", ref)
        ref_cam = m.group(1) if m else None
        if row["mode"] == "multi_frame":
            if k != len(row["images"]) - 1:  # boxes refer to the last (current) frame
                continue
        elif cam is not None and ref_cam != cam:
            continue
        # pixels on the written image: it is both the "original" and the image the processor is fed
        xyxy = parse_box(box, (w, h), cfg.get("box_format", "qwen2-vl"), fed_size=(w, h),
                         min_pixels=int(cfg.get("min_pixels", 3136)), max_pixels=int(cfg.get("max_pixels", 200704)))
        if xyxy is not None:
            marks.append(Mark(str(n_ref), _RED, tuple(v * scale for v in xyxy), " ".join(ref.split())))
    objs = row.get("referred_objects", row.get("objects", []))
    for i, o in enumerate(objs):
        if o["image_index"] != k:
            continue
        ow, oh = o["image_size"]
        x1, y1, x2, y2 = o["xyxy"]
        sx, sy = w / ow * scale, h / oh * scale
        marks.append(Mark(_letters(i), _GREEN, (x1 * sx, y1 * sy, x2 * sx, y2 * sy),
                          f"{_short(o['track_id'])} {o['category']} ({o['camera']})"))
    return marks


def _render_tile(img: np.ndarray, name: str, marks: list[Mark]) -> list[Rect]:
    """Draw boxes, leader lines, the caption and the markers on ``img`` (in place); returns the text rects."""
    import cv2

    bounds = (img.shape[1], img.shape[0])
    cw, ch = _text_size(name, _MARK_SCALE)
    caption = Rect(0, 0, min(cw, bounds[0]), min(ch, bounds[1]))
    taken, tags = [caption], []
    for mk in sorted(marks, key=lambda m: m.colour != _GREEN):  # the thin red box on top of its green one
        x1, y1, x2, y2 = (int(round(v)) for v in mk.xyxy)
        cv2.rectangle(img, (x1, y1), (x2, y2), mk.colour, 2 if mk.colour == _GREEN else 1)
    for mk in marks:  # placed in order, each avoiding the caption and the markers before it
        r = place(_text_size(mk.key, _MARK_SCALE), mk.xyxy, bounds, taken, below=mk.colour == _GREEN)
        if r is not None:
            taken.append(r)
            tags.append((r, mk))
    for r, mk in tags:  # lines under every marker, so none crosses a digit
        _leader(img, r, mk.xyxy, mk.colour)
    _draw_tag(img, caption, name, _BLACK)
    for r, mk in tags:
        _draw_tag(img, r, mk.key, mk.colour)
    return taken


def _wrap(text: str, width: int) -> list[str]:
    """``text`` in lines no wider than ``width`` px (a word longer than that gets a line of its own)."""
    lines, cur = [], ""
    for word in text.split():
        cand = f"{cur} {word}".strip()
        if cur and _text_size(cand, _TEXT_SCALE)[0] > width:
            lines.append(cur)
            cur = word
        else:
            cur = cand
    return [*lines, cur] if cur else lines


def _legend(marks: list[Mark], width: int) -> tuple[np.ndarray, list[Rect]]:
    """The legend panel (white, ``width`` px wide): a colour key line, then one entry per marker (its marker,
    then its text wrapped beside it) flowed into columns; returns (panel, text rects)."""
    import cv2

    head = ("red = box read back from the text (number: ref in the dialogue); green = referred_objects "
            "annotation (letter)")
    key_w = max((_text_size(mk.key, _MARK_SCALE)[0] for mk in marks), default=0)  # texts start in one column
    rows = [(None, _wrap(head, width - 2 * _PAD))]
    rows += [(mk, _wrap(mk.text, LEGEND_COL_W - 3 * _PAD - key_w)) for mk in marks]
    line_h = _text_size("Ag", _TEXT_SCALE)[1]
    cols = max(1, width // LEGEND_COL_W)
    placed, y, x_col, row_h = [], _PAD, 0, 0
    for mk, lines in rows:
        if mk is None:  # the key spans the panel
            placed.append((Rect(_PAD, y, width - _PAD, y + line_h * len(lines)), mk, lines))
            y += line_h * len(lines) + _PAD
            continue
        text_w = max(_text_size(t, _TEXT_SCALE)[0] for t in lines) if lines else 0
        x0 = _PAD + x_col * LEGEND_COL_W
        h = max(line_h * max(1, len(lines)), line_h)
        placed.append((Rect(x0, y, min(x0 + key_w + _PAD + text_w, width), y + h), mk, lines))
        row_h = max(row_h, h)
        x_col += 1
        if x_col == cols:
            x_col, y, row_h = 0, y + row_h + _PAD, 0
    height = y + row_h + _PAD
    panel = np.full((height, width, 3), 255, np.uint8)
    for r, mk, lines in placed:
        x = r.x1
        if mk is not None:
            _draw_tag(panel, Rect(x, r.y1, x + _text_size(mk.key, _MARK_SCALE)[0], r.y1 + line_h), mk.key, mk.colour)
            x += key_w + _PAD
        for j, t in enumerate(lines):
            (_, th), _ = cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, _TEXT_SCALE, _THICK)
            cv2.putText(panel, t, (x, r.y1 + j * line_h + 2 + th), cv2.FONT_HERSHEY_SIMPLEX, _TEXT_SCALE, _BLACK,
                        _THICK, cv2.LINE_AA)
    return panel, [r for r, _, _ in placed]


def layout_sample(row: dict, data_dir: Path, cfg: dict) -> tuple[np.ndarray, list[Rect]]:
    """(preview image RGB uint8, every text rectangle drawn on it: captions, markers, legend entries)."""
    import cv2

    views = [m.group(1) for m in re.finditer(r"(\S+): <image>", "\n".join(x["content"] for x in row["messages"]))]
    tiles, rects, marks, x_off = [], [], [], 0
    for k, rel in enumerate(row["images"]):
        img = cv2.imread(str(data_dir / rel), cv2.IMREAD_COLOR)
        if img is None:
            raise ConfigError(f"cannot read {data_dir / rel} (referenced by sample {row['id']})")
        scale = TILE_H / img.shape[0]  # scaled before drawing, so marks and lines are crisp at one size
        img = cv2.resize(img[:, :, ::-1], (max(1, round(img.shape[1] * scale)), TILE_H))
        img = np.ascontiguousarray(img)
        cam = views[k] if k < len(views) else None
        name = cam if row["mode"] != "multi_frame" else (
            f"frame {k + 1}{' (current)' if k == len(row['images']) - 1 else ''}")
        tile_marks = _tile_marks(row, k, cam, cfg, scale)
        rects += [r.shifted(x_off, 0) for r in _render_tile(img, name or f"image {k + 1}", tile_marks)]
        marks += [m for m in tile_marks if m not in marks]
        tiles.append(img)
        x_off += img.shape[1]
    if not tiles:
        return np.full((64, 256, 3), 255, np.uint8), []
    strip = np.concatenate(tiles, axis=1)
    width = max(strip.shape[1], LEGEND_COL_W)
    top = np.full((TILE_H, width, 3), 255, np.uint8)
    top[:, :strip.shape[1]] = strip
    # one legend entry per marker key (a ref seen in two views is listed once), refs by number, then annotations
    unique = {(m.key, m.colour): m for m in marks}
    order = sorted(unique.values(), key=lambda m: (m.colour != _RED, int(m.key) if m.key.isdigit() else 0, m.key))
    panel, legend = _legend(order, width)
    return np.concatenate([top, panel], axis=0), rects + [r.shifted(0, TILE_H) for r in legend]


def render_sample(row: dict, data_dir: Path, cfg: dict) -> np.ndarray:
    """The preview image (RGB uint8) of one row: its images side by side with boxes and markers, the legend
    below."""
    return layout_sample(row, data_dir, cfg)[0]


def render_preview(data_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None, n: int = 16,
                   split: str = "train") -> Path:
    """Write ``n`` previewed samples of ``split`` (PNG each + ``index.html``) to ``out_dir`` (default
    ``DIR/preview``); returns the HTML path."""
    import cv2

    data = Path(data_dir)
    jsonl = data / f"{split}.jsonl"
    if not jsonl.exists():
        raise ConfigError(f"{jsonl} does not exist (splits here: {sorted(p.stem for p in data.glob('*.jsonl'))})")
    cfg = _build_config(data)
    rows = [json.loads(line) for line in jsonl.open()]
    if not rows:
        raise ConfigError(f"{jsonl} has no samples")
    k = min(n, len(rows))
    picks = sorted({round(i * (len(rows) - 1) / max(1, k - 1)) for i in range(k)})
    out = Path(out_dir) if out_dir is not None else data / "preview"
    out.mkdir(parents=True, exist_ok=True)
    parts = [f"<html><head><meta charset='utf-8'><title>preview {html.escape(str(data))}</title><style>"
             "body{font-family:sans-serif} pre{white-space:pre-wrap;background:#f6f6f6;padding:6px} "
             ".ref{background:#fde2e2} .row{display:flex;gap:12px;align-items:flex-start} "
             ".row img{max-width:72%} .refs{font-size:13px} .refs li{margin-bottom:4px} "
             "code{background:#eee}</style></head><body>",
             f"<h1>{html.escape(data.name)} / {split}: {len(picks)} of {len(rows)} samples</h1>",
             f"<p>box_format <b>{html.escape(str(cfg.get('box_format')))}</b>; green = objects field (letters), "
             "red = boxes decoded from the text (numbers); the legend under each image names every marker.</p>"]
    for j, i in enumerate(picks):
        row = rows[i]
        png = out / f"sample_{j:03d}.png"
        ok, buf = cv2.imencode(".png", render_sample(row, data, cfg)[:, :, ::-1])
        if not ok:
            raise OSError(f"cannot encode {png}")
        png.write_bytes(buf.tobytes())
        dialogue = "\n\n".join(f"[{m['role']}] {m['content']}" for m in row["messages"] if m["role"] != "system")
        text = html.escape(dialogue)
        text = re.sub(r"(&lt;ref&gt;.*?&lt;/box&gt;)", r"<span class='ref'>\1</span>", text)
        refs = _refs(row)
        items = "".join(f"<li>{html.escape(r)} <code>{html.escape(b)}</code></li>" for r, b in refs)
        listing = (f"<div class='refs'><b>refs (red markers)</b><ol>{items}</ol></div>" if refs
                   else "<div class='refs'><b>no refs with boxes</b></div>")
        parts.append(f"<h2>{html.escape(row['id'])}</h2><div class='row'><img src='{png.name}'>{listing}</div>"
                     f"<pre>{text}</pre>")
    parts.append("</body></html>")
    index = out / "index.html"
    index.write_text("\n".join(parts))
    return index
