"""``workbench preview DIR``: draw a built instruction set's boxes and refs on its images (HTML + PNGs).

For each previewed sample one PNG shows its images side by side with

* **green** boxes: the ``referred_objects`` field (``objects`` in builds before it was renamed) (pixel boxes on the original image, scaled to the written image),
  labelled ``track_id category`` (below the box);
* **red** boxes: every ``<ref>…</ref><box>…</box>`` in the messages, decoded back from the text with the
  build's ``box_format`` (and Qwen2.5-VL min/max pixels) by :func:`workbench.builders.boxes.parse_box`, the
  parser ``workbench eval vlm`` scores with (a box text it rejects is not drawn), labelled with the ref's
  number and first words (above the box).

Labels sit on filled boxes of their colour so they stay legible on any image; each tile is captioned with
its camera (or frame). A red box sitting on its green box means the text says what the annotation says.

``index.html`` shows each sample's PNG with its numbered refs (text + box) listed beside it and its
dialogue below (refs highlighted). Samples are picked evenly over the split, so the same build always
previews the same samples.
"""

from __future__ import annotations

import html
import json
import os
import re
from pathlib import Path

import numpy as np
import yaml

from workbench.builders.boxes import REF_BOX_RE, parse_box
from workbench.errors import ConfigError

_GREEN, _RED = (40, 200, 40), (230, 40, 40)  # RGB


def _build_config(data_dir: Path) -> dict:
    p = data_dir / "config.yaml"
    if not p.exists():
        raise ConfigError(f"{data_dir} has no config.yaml: not a `workbench build instruct` output")
    cfg = yaml.safe_load(p.read_text()) or {}
    return cfg.get("instruct", cfg)


_FONT_SCALE, _FONT_THICK = 0.4, 1


def _label(img: np.ndarray, text: str, org: tuple[int, int], bg: tuple[int, int, int], *, below: bool = False) -> None:
    """Text on a filled box of colour ``bg`` (white or black text, whichever contrasts), kept inside the
    image: above ``org`` (a box's top-left corner), or below it with ``below``."""
    import cv2

    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, _FONT_SCALE, _FONT_THICK)
    h, w = img.shape[:2]
    x = int(min(max(0, org[0]), max(0, w - tw - 4)))
    y0 = org[1] if below else org[1] - th - base - 3
    y0 = int(min(max(0, y0), max(0, h - th - base - 3)))
    cv2.rectangle(img, (x, y0), (x + tw + 4, y0 + th + base + 3), bg, -1)
    fg = (0, 0, 0) if sum(bg) > 382 else (255, 255, 255)
    cv2.putText(img, text, (x + 2, y0 + th + 1), cv2.FONT_HERSHEY_SIMPLEX, _FONT_SCALE, fg, _FONT_THICK, cv2.LINE_AA)


def _short(track_id: str) -> str:
    """nuScenes instance tokens are 32 hex digits: the first 6 are enough to tell objects apart in a picture."""
    return track_id if len(track_id) <= 10 else track_id[:6] + ".."


def _draw(img: np.ndarray, xyxy: list[float], colour: tuple[int, int, int], label: str, thick: int,
          below: bool = False) -> None:
    """A box and its label on a filled background (above the box, or below it with ``below``, so the
    annotation's and the text's labels of one object do not cover each other)."""
    import cv2

    x1, y1, x2, y2 = (int(round(v)) for v in xyxy)
    cv2.rectangle(img, (x1, y1), (x2, y2), colour, thick)
    if label:
        _label(img, label[:32], (x1, y2 + 1) if below else (x1, y1), colour, below=below)


def _refs(row: dict) -> list[tuple[str, str]]:
    """(ref text, box text) of every ``<ref>…</ref><box>…</box>`` in the dialogue, first mention only (a
    DriveLM dialogue names one object many times), numbered in this order in the PNG and the HTML."""
    found = [(m.group(1), m.group(2)) for x in row["messages"] if x["role"] != "system"
             for m in REF_BOX_RE.finditer(x["content"])]
    return list(dict.fromkeys(found))


def render_sample(row: dict, data_dir: Path, cfg: dict) -> np.ndarray:
    """The preview image (RGB uint8) of one row: its images side by side with boxes drawn."""
    import cv2

    tiles = []
    views = [m.group(1) for m in re.finditer(r"(\S+): <image>", "\n".join(x["content"] for x in row["messages"]))]
    refs = _refs(row)
    for k, rel in enumerate(row["images"]):
        img = cv2.imread(str(data_dir / rel), cv2.IMREAD_COLOR)
        if img is None:
            raise ConfigError(f"cannot read {data_dir / rel} (referenced by sample {row['id']})")
        img = np.ascontiguousarray(img[:, :, ::-1])
        w, h = row["image_sizes"][k]
        for o in row.get("referred_objects", row.get("objects", [])):
            if o["image_index"] != k:
                continue
            ow, oh = o["image_size"]
            x1, y1, x2, y2 = o["xyxy"]
            _draw(img, [x1 * w / ow, y1 * h / oh, x2 * w / ow, y2 * h / oh], _GREEN, f"{_short(o['track_id'])} {o['category']}", 2,
                  below=True)
        cam = views[k] if k < len(views) else None
        for n_ref, (ref, box) in enumerate(refs, 1):
            m = re.match(r"In (\S+?),\s*(.*)", ref)
            ref_cam, words = (m.group(1), m.group(2)) if m else (None, ref)
            if row["mode"] == "multi_frame":
                if k != len(row["images"]) - 1:  # boxes refer to the last (current) frame
                    continue
            elif cam is not None and ref_cam != cam:
                continue
            # pixels on the written image: it is both the "original" and the image the processor is fed
            xyxy = parse_box(box, (w, h), cfg.get("box_format", "qwen2-vl"), fed_size=(w, h),
                             min_pixels=int(cfg.get("min_pixels", 3136)), max_pixels=int(cfg.get("max_pixels", 200704)))
            if xyxy is not None:
                _draw(img, xyxy, _RED, f"{n_ref} " + " ".join(words.split()[:4]), 1)
        if img.shape[0] != 448:
            img = cv2.resize(img, (max(1, round(img.shape[1] * 448 / img.shape[0])), 448))
        name = cam if row["mode"] != "multi_frame" else (
            f"frame {k + 1}{' (current)' if k == len(row['images']) - 1 else ''}")
        _label(img, name or f"image {k + 1}", (0, 0), (0, 0, 0), below=True)
        tiles.append(img)
    if not tiles:
        return np.full((64, 256, 3), 255, np.uint8)
    return np.concatenate(tiles, axis=1)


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
             f"<p>box_format <b>{html.escape(str(cfg.get('box_format')))}</b>; green = objects field, "
             "red = boxes decoded from the text.</p>"]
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
        listing = (f"<div class='refs'><b>refs (red labels)</b><ol>{items}</ol></div>" if refs
                   else "<div class='refs'><b>no refs with boxes</b></div>")
        parts.append(f"<h2>{html.escape(row['id'])}</h2><div class='row'><img src='{png.name}'>{listing}</div>"
                     f"<pre>{text}</pre>")
    parts.append("</body></html>")
    index = out / "index.html"
    index.write_text("\n".join(parts))
    return index
