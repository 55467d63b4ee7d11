"""``workbench inspect``: a summary of any log source, and ``--check`` validation.

``summarize(spec)`` streams episodes once and returns a JSON-able dict (frames, episodes, duration,
cameras, objects per category, steer/brake/command histograms, reader extras such as frames without CAN).
``check_episodes(spec)`` returns :class:`~workbench.logs.base.Problem` s, each naming file, record and
field: missing or undecodable images, NaN/inf, values out of range, non-monotonic or duplicate
timestamps, unknown categories/commands/actions, and whatever the reader itself finds (broken table
references). Errors make ``inspect --check`` exit non-zero; warnings do not.
"""

from __future__ import annotations

import math
import os
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from tqdm import tqdm

from workbench.errors import LogError
from workbench.logs.base import LogReader, Problem
from workbench.logs.schema import (
    CATEGORIES,
    LANE_RELATIONS,
    META_ACTIONS,
    NAV_COMMANDS,
    QA_KINDS,
    Episode,
    Frame,
)
from workbench.logs.spec import DatasetSpec

MAX_SPEED_MPS = 70.0  # 252 km/h: anything faster in a driving log is a unit error
STEER_BINS = np.array([-1.0, -0.5, -0.2, -0.1, -0.04, 0.04, 0.1, 0.2, 0.5, 1.0])


def _reader(spec_or_reader: DatasetSpec | LogReader) -> LogReader:
    return spec_or_reader if isinstance(spec_or_reader, LogReader) else spec_or_reader.reader()


def _iter_episodes_safely(reader: LogReader, problems: list[Problem] | None) -> Iterator[Episode]:
    """Yield episodes; a LogError from the reader becomes a Problem (reading stops at the broken input)."""
    try:
        yield from reader.iter_episodes()
    except LogError as e:
        if problems is None:
            raise
        problems.append(Problem.from_error(e))


def _where(frame: Frame) -> str:
    return f"{frame.episode_id}/{frame.index}"


def _finite(values: Any) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in (values if isinstance(values, (list, tuple)) else [values]))
    except (TypeError, ValueError):
        return False


def check_image(path: str) -> str | None:
    """None when the image decodes fully, else the reason. JPEGs decode at reduced scale (``draft``):
    enough to find truncation and corruption at several times the speed of a full decode."""
    from PIL import Image

    if not os.path.exists(path):
        return "image file is missing"
    try:
        with Image.open(path) as im:
            if im.format == "JPEG":
                im.draft("RGB", (im.width // 8, im.height // 8))
            im.load()
    except Exception as e:  # PIL raises many types for corrupt data
        return f"image does not decode: {e}"
    return None


def check_frame(frame: Frame, file: str | None, decode_images: bool = True,
                report_missing_images: bool = True) -> list[Problem]:
    out: list[Problem] = []
    rec = _where(frame)

    def err(msg: str, fld: str, severity: str = "error") -> None:
        out.append(Problem(severity, msg, file, rec, fld))

    for name, cam in frame.cameras.items():
        # An image problem names the image file itself (the record and field say which frame refers to it).
        exists = os.path.exists(cam.image_path)
        if not exists and report_missing_images:
            out.append(Problem("error", "image file is missing", cam.image_path, rec, f"cameras.{name}.image_path"))
        elif exists and decode_images:
            reason = check_image(cam.image_path)
            if reason:
                out.append(Problem("error", reason, cam.image_path, rec, f"cameras.{name}.image_path"))
        if cam.width <= 0 or cam.height <= 0:
            err(f"image size {cam.width}x{cam.height} is not positive", f"cameras.{name}.width")
        if cam.intrinsics is not None and not _finite([v for row in cam.intrinsics for v in row]):
            err("intrinsics contain NaN/inf", f"cameras.{name}.intrinsics")
    ego = frame.ego
    for fld, val in (("position", ego.position), ("heading", ego.heading), ("speed", ego.speed),
                     ("velocity", ego.velocity), ("acceleration", ego.acceleration), ("yaw_rate", ego.yaw_rate)):
        if not _finite(val):
            err(f"{val!r} is not finite", f"ego.{fld}")
    if _finite(ego.speed) and not 0.0 <= ego.speed <= MAX_SPEED_MPS:
        err(f"speed {ego.speed} m/s is outside [0, {MAX_SPEED_MPS}]", "ego.speed")
    if frame.controls is not None:
        c = frame.controls
        for fld, val, lo, hi in (("steer", c.steer, -1.0, 1.0), ("throttle", c.throttle, 0.0, 1.0), ("brake", c.brake, 0.0, 1.0)):
            if not _finite(val):
                err(f"{val!r} is not finite", f"controls.{fld}")
            elif not lo <= val <= hi:
                err(f"{val} is outside [{lo}, {hi}]", f"controls.{fld}")
    if frame.command is not None and frame.command not in NAV_COMMANDS:
        err(f"unknown navigation command {frame.command!r}", "command")
    if frame.meta_action is not None and frame.meta_action not in META_ACTIONS:
        err(f"unknown meta-action {frame.meta_action!r}", "meta_action")
    for q_i, qa in enumerate(frame.qa):
        if qa.kind not in QA_KINDS:
            err(f"unknown QA kind {qa.kind!r}", f"qa[{q_i}].kind", "warning")
    for o_i, obj in enumerate(frame.objects):
        base = f"objects[{o_i}]"
        if obj.category not in CATEGORIES:
            err(f"unknown category {obj.category!r}", f"{base}.category")
        if obj.lane_relation is not None and obj.lane_relation not in LANE_RELATIONS:
            err(f"unknown lane relation {obj.lane_relation!r}", f"{base}.lane_relation")
        if obj.box is not None and not (_finite(obj.box.center) and _finite(obj.box.size) and _finite(obj.box.yaw)):
            err("3D box contains NaN/inf", f"{base}.box")
        if not _finite(obj.velocity):
            err("velocity contains NaN/inf", f"{base}.velocity")
        for cam_name, b in obj.boxes_2d.items():
            x1, y1, x2, y2 = b.xyxy
            cam = frame.cameras.get(cam_name)
            if not _finite(b.xyxy):
                err("2D box contains NaN/inf", f"{base}.boxes_2d.{cam_name}")
            elif not (x1 < x2 and y1 < y2):
                err(f"2D box {b.xyxy} is empty or inverted", f"{base}.boxes_2d.{cam_name}")
            elif cam is not None and not (0 <= x1 and 0 <= y1 and x2 <= cam.width + 0.5 and y2 <= cam.height + 0.5):
                err(f"2D box {b.xyxy} is outside the {cam.width}x{cam.height} image", f"{base}.boxes_2d.{cam_name}")
    return out


def require_valid_values(ep: Episode, file: str | None) -> Episode:
    """``ep`` when every frame's values pass :func:`check_frame` (non-finite numbers, out-of-range controls,
    unknown categories, commands or meta-actions; images are not opened), else a :class:`LogError` naming the
    first bad file, record and field: what the builders read, so a NaN never reaches training data."""
    for frame in ep.frames:
        errors = [p for p in check_frame(frame, file, decode_images=False, report_missing_images=False)
                  if p.severity == "error"]
        if errors:
            p = errors[0]
            more = f" (and {len(errors) - 1} more in this frame; `workbench inspect --check` lists all)" if len(errors) > 1 else ""
            raise LogError(p.message + more, file=p.file, record=p.record, field=p.field)
    return ep


def valid_episodes(reader: LogReader) -> Iterator[Episode]:
    """The reader's episodes, each checked by :func:`require_valid_values`."""
    for ep in reader.iter_episodes():
        yield require_valid_values(ep, reader.episode_file(ep))


def check_episodes(spec_or_reader: DatasetSpec | LogReader, *, decode_images: bool = True,
                   progress: bool = False) -> list[Problem]:
    """Validate every frame of a source; returns all problems found (errors and warnings)."""
    reader = _reader(spec_or_reader)
    problems = check_reader(reader)
    seen_ids: set[str] = set()
    episodes = _iter_episodes_safely(reader, problems)
    for ep in tqdm(episodes, desc="check", unit="episode", disable=not progress):
        problems.extend(check_episode(reader, ep, seen_ids, decode_images))
    return problems


def check_reader(reader: LogReader) -> list[Problem]:
    """What only the reader can see (broken table references ...), a LogError included as a problem."""
    try:
        return list(reader.check())
    except LogError as e:
        return [Problem.from_error(e)]


def check_episode(reader: LogReader, ep: Episode, seen_ids: set[str], decode_images: bool = True) -> list[Problem]:
    """The generic checks of one episode; ``seen_ids`` (updated) finds duplicate episode ids across calls."""
    problems: list[Problem] = []
    file = reader.episode_file(ep)
    if ep.episode_id in seen_ids:
        problems.append(Problem("error", "duplicate episode id", file, ep.episode_id, "episode_id"))
    seen_ids.add(ep.episode_id)
    if not ep.frames:
        problems.append(Problem("warning", "episode has no frames", file, ep.episode_id, "frames"))
    prev: Frame | None = None
    for frame in ep.frames:
        problems.extend(check_frame(frame, file, decode_images, not reader.reports_missing_images))
        if prev is not None and frame.timestamp_us <= prev.timestamp_us:
            kind = "duplicate" if frame.timestamp_us == prev.timestamp_us else "non-monotonic"
            problems.append(Problem("error", f"{kind} timestamp {frame.timestamp_us} after {prev.timestamp_us}",
                                    file, _where(frame), "timestamp_us"))
        prev = frame
    return problems


def _hist(values: list[float], bins: np.ndarray) -> dict[str, int]:
    if not values:
        return {}
    counts, edges = np.histogram(np.clip(values, bins[0], bins[-1]), bins=bins)
    return {f"[{edges[i]:+.2f},{edges[i + 1]:+.2f})": int(c) for i, c in enumerate(counts)}


def summarize(spec_or_reader: DatasetSpec | LogReader, *, progress: bool = False,
              problems: list[Problem] | None = None,
              on_episode: Callable[[Episode], None] | None = None) -> dict[str, Any]:
    """One pass over the source: counts and histograms for ``workbench inspect``.

    With ``problems`` given, a LogError from the reader is appended there (the summary then covers the episodes
    read before it) instead of being raised; ``inspect --check`` uses this to report it like any other error,
    and ``on_episode`` to check each episode in the same pass."""
    reader = _reader(spec_or_reader)
    n_frames = n_episodes = 0
    duration = 0.0
    cameras: Counter[str] = Counter()
    categories: Counter[str] = Counter()
    commands: Counter[str] = Counter()
    actions: Counter[str] = Counter()
    splits: Counter[str] = Counter()
    maps: Counter[str] = Counter()
    steer: list[float] = []
    brake_on = brake_off = no_controls = qa = crashed = 0
    speed: list[float] = []
    episodes = _iter_episodes_safely(reader, problems)
    for ep in tqdm(episodes, desc="inspect", unit="episode", disable=not progress):
        if on_episode is not None:
            on_episode(ep)
        n_episodes += 1
        duration += ep.duration_s
        maps[ep.map_name or "?"] += 1
        splits[ep.split or "?"] += 1
        for f in ep.frames:
            n_frames += 1
            cameras.update(f.cameras.keys())
            categories.update(o.category for o in f.objects)
            commands[f.command or "none"] += 1
            if f.meta_action:
                actions[f.meta_action] += 1
            qa += len(f.qa)
            crashed += int(f.crashed)
            speed.append(f.ego.speed)
            if f.controls is None:
                no_controls += 1
            else:
                steer.append(f.controls.steer)
                brake_on += int(f.controls.brake_on)
                brake_off += int(not f.controls.brake_on)
    out: dict[str, Any] = {
        "source": reader.source, "input": str(reader.input_path), "episodes": n_episodes, "frames": n_frames,
        "duration_s": round(duration, 3), "maps": dict(maps), "splits": dict(splits),
        "cameras": dict(sorted(cameras.items())), "objects_per_category": dict(categories.most_common()),
        "objects_total": int(sum(categories.values())), "qa_pairs": qa,
        "command_histogram": dict(commands.most_common()), "meta_action_histogram": dict(actions.most_common()),
        "steer_histogram": _hist(steer, STEER_BINS), "brake_on": brake_on, "brake_off": brake_off,
        "frames_without_controls": no_controls, "crashed_frames": crashed,
        "speed_mps": {"mean": float(np.mean(speed)), "max": float(np.max(speed))} if speed else {},
    }
    try:
        out.update(reader.summary_extras())
    except LogError as e:
        if problems is None:
            raise
        problems.append(Problem.from_error(e))
    return out


_MAIN_KEYS = {"input", "source", "episodes", "frames", "duration_s", "qa_pairs", "crashed_frames", "maps", "splits",
              "cameras", "objects_per_category", "objects_total", "command_histogram", "meta_action_histogram",
              "steer_histogram", "brake_on", "brake_off", "frames_without_controls", "speed_mps"}
_TITLES = {"maps": "maps / towns (episodes)", "splits": "splits (episodes)", "cameras": "cameras (frames with an image)",
           "objects_per_category": "objects per category", "command_histogram": "navigation commands (frames)",
           "meta_action_histogram": "meta-actions (frames)", "steer_histogram": "steer, -1 left .. +1 right (frames)"}


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.1f} s"
    h, rem = divmod(int(round(s)), 3600)
    return f"{h} h {rem // 60:02d} min" if h else f"{rem // 60} min {rem % 60:02d} s"


def _table(title: str, counts: dict[str, int], lines: list[str]) -> None:
    total = sum(counts.values())
    lines.append(f"  {title}:")
    width = max(len(str(k)) for k in counts)
    top = max(max(counts.values()), 1)
    for k, v in counts.items():
        pct = 100.0 * v / total if total else 0.0
        lines.append(f"    {str(k):<{width}} {v:>9,} {pct:5.1f}%  {'#' * int(round(24 * v / top))}")


def _extra(value: Any) -> str:
    """A reader extra in one line: lists by count (first few shown), mappings as k=v."""
    if isinstance(value, list):
        if not value:
            return "none"
        head = ", ".join(f"{v['episode_id']}/{v['index']}" if isinstance(v, dict) and "episode_id" in v else str(v)
                         for v in value[:5])
        return f"{len(value):,}: {head}{', ...' if len(value) > 5 else ''}"
    if isinstance(value, dict):
        return ", ".join(f"{k}={v}" for k, v in value.items()) or "none"
    return str(value)


def format_summary(s: dict[str, Any]) -> str:
    """Human-readable text of :func:`summarize`'s dict (``--json`` prints the dict itself)."""
    lines = [f"{s['input']}",
             f"  source {s['source']}: {s['episodes']:,} episode(s), {s['frames']:,} frame(s), "
             f"{_duration(s['duration_s'])} of driving"]
    with_controls = s["frames"] - s["frames_without_controls"]
    facts = [f"{s['objects_total']:,} objects"]
    if s["qa_pairs"]:
        facts.append(f"{s['qa_pairs']:,} QA pairs")
    if s["crashed_frames"]:
        facts.append(f"{s['crashed_frames']:,} crashed frame(s)")
    if with_controls:
        facts.append(f"controls on {with_controls:,} frame(s), brake on in {s['brake_on']:,}")
    else:
        facts.append("no controls")
    if s.get("speed_mps") and s["source"] != "drivelm":  # DriveLM has no ego speed
        facts.append(f"speed mean {s['speed_mps']['mean']:.1f} m/s, max {s['speed_mps']['max']:.1f} m/s")
    lines.append("  " + "; ".join(facts))
    for key in ("maps", "splits", "cameras", "objects_per_category", "command_histogram", "meta_action_histogram",
                "steer_histogram"):
        counts = s.get(key)
        if not counts or (key in ("maps", "splits") and list(counts) == ["?"]):
            continue  # a source without maps / split assignment: nothing to show
        if key == "command_histogram" and list(counts) == ["none"]:
            lines.append("  navigation commands: none in this source")
            continue
        if key == "steer_histogram" and not any(counts.values()):
            continue
        _table(_TITLES[key], counts, lines)
    extras = {k: v for k, v in s.items() if k not in _MAIN_KEYS and v not in (None, {}, "")}
    if extras:
        lines.append("  source details:")
        for k, v in extras.items():
            lines.append(f"    {k.replace('_', ' ')}: {_extra(v)}")
    return "\n".join(lines)
