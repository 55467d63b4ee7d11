"""Episode videos of the closed loop (``workbench drive … video=failed|all``): people look at driving, they do not
read it.

One animated GIF per episode (``RUN/videos/<config>/<episode>.gif``, one frame per decision at the loop's 2 Hz, so
it plays in real time; GIFs play inline in a rendered ``report.md``), or an MP4 (``video_format=mp4``, OpenCV's
``mp4v``). Each frame is the ego-view BEV the agent saw with a side panel: time, speed, the decision (and a
fallback), the decisions of the retrieved memories with their cosine similarity (a reflection memory marked ``R``),
and, on the last frame, the collision and what reflection wrote.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from workbench.fileio import atomic_path

VIDEO_MODES = ("off", "failed", "all")
VIDEO_FORMATS = ("gif", "mp4")
PANEL_PX = 200
_COLOURS = {"AC": (40, 160, 40), "DC": (200, 120, 0), "STOP": (200, 30, 30), "IDLE": (90, 90, 90),
            "LCL": (30, 90, 200), "LCR": (30, 90, 200)}


def _text(img: np.ndarray, text: str, y: int, colour=(20, 20, 20), scale: float = 0.42, thick: int = 1) -> None:
    import cv2

    cv2.putText(img, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


class EpisodeVideo:
    """Frames of one episode; :meth:`add` per decision, :meth:`finish` once it ended, :meth:`write`."""

    def __init__(self, title: str):
        self.title = title
        self.frames: list[np.ndarray] = []
        self.hold = 0

    def _panel(self, height: int) -> np.ndarray:
        panel = np.full((height, PANEL_PX, 3), 245, np.uint8)
        _text(panel, self.title[:28], 16, scale=0.38)
        return panel

    def add(self, image: np.ndarray, t_s: float, speed_mps: float, decision: str, fallback: str | None,
            retrieved: list[tuple[str, float, str | None]]) -> None:
        """``retrieved``: (memory id, cosine, its decision) of the shown memories."""
        image = np.ascontiguousarray(image[..., :3], dtype=np.uint8)
        panel = self._panel(image.shape[0])
        _text(panel, f"t = {t_s:5.1f} s", 40)
        _text(panel, f"speed {speed_mps:4.1f} m/s", 60)
        _text(panel, decision, 96, _COLOURS.get(decision, (20, 20, 20)), scale=0.9, thick=2)
        if fallback:
            _text(panel, f"fallback: {fallback}", 118, (200, 30, 30))
        if retrieved:
            _text(panel, "memories:", 142)
        for i, (mid, sim, dec) in enumerate(retrieved[:5]):
            mark = " R" if mid.endswith("#reflection") else ""
            _text(panel, f"{dec or '?':>4}  {sim:.3f}{mark}", 162 + 18 * i, _COLOURS.get(dec or "", (20, 20, 20)))
        self.frames.append(np.concatenate([image, panel], axis=1))

    def finish(self, end: str, collided: bool, reflection: dict | None) -> None:
        """Hold the last frame with the episode's end and the reflection written on it."""
        if not self.frames:
            return
        last = self.frames[-1].copy()
        panel = last[:, -PANEL_PX:]
        y = panel.shape[0] - 64
        _text(panel, ("COLLISION" if collided else f"end: {end}"), y, (200, 30, 30) if collided else (20, 20, 20),
              scale=0.55, thick=2)
        if reflection:
            _text(panel, f"reflection: {reflection.get('appended', 0)} memories", y + 22, (30, 90, 200))
            _text(panel, f"({reflection.get('corrected', 0)} corrections)", y + 40, (30, 90, 200))
        self.frames[-1] = last
        self.hold = 3  # the outcome stays 3 more frames (1.5 s at 2 Hz)

    def write(self, path: Path, fps: float, fmt: str = "gif") -> Path | None:
        if not self.frames:
            return None
        path = path.with_suffix(f".{fmt}")
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            if fmt == "gif":
                from PIL import Image

                images = [Image.fromarray(f) for f in self.frames]
                period_ms = int(round(1000 / fps))
                durations = [period_ms] * (len(images) - 1) + [period_ms * (1 + self.hold)]
                images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=durations,
                               loop=0, optimize=False)
            else:
                import cv2

                h, w = self.frames[0].shape[:2]
                tmp_mp4 = Path(str(tmp) + ".mp4")  # OpenCV picks the container by the extension
                writer = cv2.VideoWriter(str(tmp_mp4), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                for f in self.frames + [self.frames[-1]] * self.hold:
                    writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
                writer.release()
                tmp_mp4.replace(tmp)
        return path
