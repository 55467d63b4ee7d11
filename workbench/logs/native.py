"""The workbench's native on-disk log format: a frame folder per episode.

```
ROOT/                         a dataset: one folder per episode (or ROOT is itself one episode folder)
  EPISODE_ID/
    episode.json              Episode.meta_dict(): schema_version, episode_id, source, map_name, frame_rate_hz, ...
    frames.jsonl              one Frame.to_dict() per line, in time order, each with "schema_version"
    images/CAMERA/000000.png  image paths in frames.jsonl are relative to the episode folder
```

Writing is atomic per episode: frames and images go to ``ROOT/.EPISODE_ID.partial/`` and the folder is
renamed into place by :meth:`EpisodeWriter.close`, so a killed writer leaves every finished episode intact
and no half episode that looks finished. A finished episode is never overwritten unless asked.
Reading back gives the same frames (``Frame.to_dict`` equal) with absolute image paths.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.config import load_yaml
from workbench.errors import ConfigError, LogError
from workbench.fileio import iter_jsonl
from workbench.logs.base import LogReader, Problem, register_reader
from workbench.logs.schema import SCHEMA_VERSION, Episode, Frame

EPISODE_FILE = "episode.json"
FRAMES_FILE = "frames.jsonl"
PARTIAL_SUFFIX = ".partial"


@functools.lru_cache(maxsize=1)
def _fpng():
    """fpng (MIT; the ``sim`` extra) writes standard, lossless PNG 2-3x faster than zlib level 1, which is
    most of the recorder's cost; None when it is not installed (cv2 then encodes)."""
    try:
        import fpng
    except ImportError:
        return None
    return fpng


def _encode_image(path: Path, image: np.ndarray) -> None:
    import cv2

    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an H×W×3 uint8 RGB image, got {image.shape} {image.dtype}")
    suffix = path.suffix.lower()
    if suffix == ".png" and (fpng := _fpng()) is not None:
        path.write_bytes(fpng.from_ndarray(np.ascontiguousarray(image)))  # RGB in, lossless
        return
    if suffix in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, 95]
    else:
        # Lossless either way; no row filter encodes flat rendered images about 3x faster.
        params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    # cvtColor gives contiguous BGR memory; encoding the strided view image[:, :, ::-1] costs ~1 ms more a frame.
    ok, buf = cv2.imencode(path.suffix, cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise OSError(f"could not encode {path}")
    path.write_bytes(buf.tobytes())


def episode_folder_name(episode_id: str) -> str:
    """Folder of an episode: its id with ``/`` (nested CARLA route ids) flattened to ``__``; the real id
    stays in ``episode.json``."""
    if not episode_id or episode_id.startswith(".") or "\\" in episode_id:
        raise ValueError(f"episode id {episode_id!r} cannot name a folder")
    return episode_id.replace("/", "__")


class EpisodeWriter:
    """Stream frames of one episode into the native format; ``close()`` publishes it atomically.

    ``add_frame(frame, images)``: ``images`` maps camera name -> an RGB uint8 array (encoded here, as
    ``image_ext``) or an existing image file (copied). Cameras in ``frame.cameras`` without an entry in
    ``images`` must already point at files; they are copied too, so the episode folder is self-contained.
    """

    def __init__(self, root: str | Path, episode: Episode, *, image_ext: str = ".png", overwrite: bool = False):
        self.root = Path(root)
        self.episode = episode
        self.image_ext = image_ext if image_ext.startswith(".") else f".{image_ext}"
        folder = episode_folder_name(episode.episode_id)
        self.final_dir = self.root / folder
        if self.final_dir.exists() and not overwrite:
            raise FileExistsError(f"{self.final_dir} already exists (a finished episode); pass overwrite=True to replace it")
        self.overwrite = overwrite
        self.tmp_dir = self.root / f".{folder}{PARTIAL_SUFFIX}"
        if self.tmp_dir.exists():
            shutil.rmtree(self.tmp_dir)  # left by a killed writer: start this episode over
        (self.tmp_dir / "images").mkdir(parents=True)
        self._frames = open(self.tmp_dir / FRAMES_FILE, "w")
        self.num_frames = 0
        self._last_ts: int | None = None

    def add_frame(self, frame: Frame, images: dict[str, np.ndarray | str | Path] | None = None) -> Frame:
        images = images or {}
        if self._last_ts is not None and frame.timestamp_us <= self._last_ts:
            raise LogError(f"timestamp {frame.timestamp_us} is not after the previous {self._last_ts}",
                           file=str(self.final_dir / FRAMES_FILE), record=frame.index, field="timestamp_us")
        self._last_ts = frame.timestamp_us
        d = frame.to_dict()
        for name, cam in d["cameras"].items():
            src = images.get(name, cam["image_path"])
            ext = self.image_ext if isinstance(src, np.ndarray) else Path(src).suffix
            rel = Path("images") / name / f"{frame.index:06d}{ext}"
            dst = self.tmp_dir / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(src, np.ndarray):
                _encode_image(dst, src)
                cam["height"], cam["width"] = int(src.shape[0]), int(src.shape[1])
            else:
                shutil.copyfile(src, dst)
            cam["image_path"] = rel.as_posix()
        self._frames.write(json.dumps(d, separators=(",", ":")) + "\n")
        self.num_frames += 1
        return frame

    def close(self) -> Path:
        self._frames.close()
        meta = self.episode.meta_dict()
        meta["num_frames"] = self.num_frames
        (self.tmp_dir / EPISODE_FILE).write_text(json.dumps(meta, indent=1))
        if self.final_dir.exists() and self.overwrite:
            shutil.rmtree(self.final_dir)
        os.replace(self.tmp_dir, self.final_dir)
        return self.final_dir

    def abort(self) -> None:
        self._frames.close()
        shutil.rmtree(self.tmp_dir, ignore_errors=True)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_episode(episode: Episode, root: str | Path, *, overwrite: bool = False,
                  images: dict[int, dict[str, np.ndarray]] | None = None, image_ext: str = ".png") -> Path:
    """Write a whole episode (images copied from the frames' paths, or taken from ``images[frame.index]``)."""
    with EpisodeWriter(root, episode, overwrite=overwrite, image_ext=image_ext) as w:
        for f in episode.frames:
            w.add_frame(f, (images or {}).get(f.index))
    return w.final_dir


def finished_episode_dirs(root: str | Path) -> list[Path]:
    root = Path(root)
    if (root / FRAMES_FILE).exists():
        return [root]
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and (p / EPISODE_FILE).exists())


def read_episode_dir(ep_dir: Path, cameras: list[str] | None = None) -> Episode:
    meta_path = ep_dir / EPISODE_FILE
    try:
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    except json.JSONDecodeError as e:
        raise LogError(f"malformed JSON: {e}", file=str(meta_path)) from None
    if meta and meta.get("schema_version") != SCHEMA_VERSION:
        raise LogError(f"schema_version {meta.get('schema_version')!r} is not supported (expected {SCHEMA_VERSION})",
                       file=str(meta_path), field="schema_version")
    frames_path = ep_dir / FRAMES_FILE
    frames: list[Frame] = []
    for lineno, d in iter_jsonl(frames_path):
        try:
            frame = Frame.from_dict(d)
        except LogError as e:
            raise LogError(e.reason, file=str(frames_path), record=f"line {lineno}", field=e.field) from None
        for cam in frame.cameras.values():
            if not os.path.isabs(cam.image_path):
                cam.image_path = str(ep_dir / cam.image_path)
        if cameras is not None:
            frame.cameras = {k: v for k, v in frame.cameras.items() if k in cameras}
        frames.append(frame)
    episode_id = meta.get("episode_id", frames[0].episode_id if frames else ep_dir.name)
    return Episode(episode_id=episode_id, source=meta.get("source", "native"), map_name=meta.get("map_name", ""),
                   frame_rate_hz=float(meta.get("frame_rate_hz", 0.0)), frames=frames, split=meta.get("split"),
                   extras=dict(meta.get("extras") or {}))


@dataclass
class NativeOptions:
    # A collection whose collect run has not finished (collect_config.yaml without stats.json) is refused: its
    # episodes are a prefix of the planned ones, so a bank built from it would be silently partial.
    allow_unfinished: bool = False


def unfinished_collection(path: str | Path) -> str | None:
    """Why the collection at ``path`` is unfinished (``workbench collect`` writes ``stats.json`` once every
    planned episode is), or None for a finished collection or a folder that is not one."""
    root = Path(path)
    cfg_file = root / "collect_config.yaml"
    if not cfg_file.is_file() or (root / "stats.json").is_file():
        return None
    try:
        planned = int(load_yaml(cfg_file).get("episodes", 0))
    except (ConfigError, TypeError, ValueError):
        planned = 0
    done = len(finished_episode_dirs(root))
    return (f"an unfinished collection ({done} of {planned or '?'} planned episodes finished, no stats.json): run "
            "the same `workbench collect` command again to finish it, or pass options.allow_unfinished=true")


@register_reader
class NativeReader(LogReader):
    """Reads the native frame-folder format (a folder of episodes, or a single episode folder)."""

    source = "native"
    Options = NativeOptions

    def episode_file(self, episode: Episode) -> str:
        d = self.input_path
        return str((d if (d / FRAMES_FILE).exists() else d / episode_folder_name(episode.episode_id)) / FRAMES_FILE)

    def episode_ids(self) -> list[str]:
        ids = []
        for d in finished_episode_dirs(self.input_path):
            try:
                ids.append(json.loads((d / EPISODE_FILE).read_text())["episode_id"])
            except (OSError, json.JSONDecodeError, KeyError):
                ids.append(d.name)
        return ids

    def check(self) -> list[Problem]:
        why = unfinished_collection(self.input_path)
        return [Problem("warning" if self.options.allow_unfinished else "error", why, str(self.input_path),
                        None, "stats.json")] if why else []

    def iter_episodes(self) -> Iterator[Episode]:
        why = None if self.options.allow_unfinished else unfinished_collection(self.input_path)
        if why:
            raise LogError(why, file=str(self.input_path))
        dirs = finished_episode_dirs(self.input_path)
        if not dirs:
            raise LogError("no native episodes here (expected EPISODE/episode.json + frames.jsonl)",
                           file=str(self.input_path))
        for d in dirs:
            yield read_episode_dir(d, self.cameras)

    @classmethod
    def detect(cls, path: Path) -> bool:
        return bool(finished_episode_dirs(path))
