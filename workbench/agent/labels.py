"""Decision labels: expert controls / trajectory -> the fast system's meta-actions (``META_ACTIONS``).

The mapping (:func:`meta_action_from_trajectory`, thresholds in :class:`LabelConfig`):

1. **Source label first**: when the frame carries its own ``meta_action`` (the simulator writes one) and
   ``prefer_source_label`` is on, that label is used.
2. **Lateral lane change** (over ``lane_change_horizon_s``, default 2 s): the ego position ``lane_change_horizon_s``
   later, expressed in the current ego frame (x forward, y left), has ``|y| >= lane_change_offset_m`` (1.2 m)
   while the heading changed by less than ``max_lane_change_heading_deg`` (15°, so turns at intersections are
   not lane changes) -> ``LCL`` for y > 0 (left), ``LCR`` for y < 0. A frame whose navigation command is
   CHANGE_LANE_LEFT/RIGHT needs only half the offset (the command says a change is under way).
3. **Longitudinal** (over ``speed_horizon_s``, default 1.0 s; the paper's 0.5–1 s window): with v0 the speed now
   and v1 the speed ``speed_horizon_s`` later (m/s):
   ``v1 < stop_speed_mps`` (0.5) -> ``STOP``; ``(v1 - v0) / Δt >= accel_mps2`` (+0.5 m/s²) -> ``AC``;
   ``<= -decel_mps2`` (-0.5 m/s²) -> ``DC``; otherwise ``IDLE``.
4. **No future** (the last frames of a log, less than ``min_horizon_s`` ahead): from the controls: speed below
   ``stop_speed_mps`` and braking -> ``STOP``; braking -> ``DC``; throttle >= ``throttle_on`` (0.3) -> ``AC``;
   else ``IDLE``. Without controls either -> ``IDLE``.

Speeds come from ``frame.ego.speed`` and positions/headings from ``frame.ego`` (world frame, metres/radians).

Per source: the thresholds are in physical units, so one set serves every frame rate. "The first frame at least
``speed_horizon_s`` ahead" is 2 frames at nuScenes' 2 Hz key frames (CAN speed; timestamps jitter by a few ms,
so the real Δt is used), 2 frames in TransFuser/TCP CARLA folders (2 Hz), 10 frames in the simulator (10 Hz,
which writes its own ``meta_action``, used first). ±0.5 m/s² over 1 s is above the noise of CAN or
pose-differenced speeds (≈0.1–0.2 m/s) and below a gentle human acceleration (≈1 m/s²). 1.2 m of lateral
offset in 2 s is a third of a 3.5 m lane: lane keeping drifts less, a lane change (3–5 s) exceeds it. The
last frames of a log (less than ``min_horizon_s`` = 0.5 s ahead, i.e. the very last frame at 2 Hz) use the
controls. Boundaries: AC/DC at exactly ±0.5 m/s², and lane change at exactly 1.2 m, are inclusive; STOP needs
v1 strictly below 0.5 m/s.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

from workbench.errors import ConfigError, LogError
from workbench.logs.schema import META_ACTIONS, Frame


@dataclass
class LabelConfig:
    """Thresholds of the meta-action labeller (seconds, m/s, m/s², metres, degrees)."""

    prefer_source_label: bool = True
    speed_horizon_s: float = 1.0
    min_horizon_s: float = 0.5  # a shorter future than this falls back to the controls
    stop_speed_mps: float = 0.5
    accel_mps2: float = 0.5
    decel_mps2: float = 0.5
    lane_change_horizon_s: float = 2.0
    lane_change_offset_m: float = 1.2
    max_lane_change_heading_deg: float = 15.0
    throttle_on: float = 0.3

    def validate(self) -> None:
        if not 0 < self.min_horizon_s <= self.speed_horizon_s:
            raise ConfigError(f"labels: need 0 < min_horizon_s <= speed_horizon_s, got {self.min_horizon_s}, "
                              f"{self.speed_horizon_s}")
        for name in ("stop_speed_mps", "accel_mps2", "decel_mps2", "lane_change_offset_m", "lane_change_horizon_s"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"labels.{name} must be > 0, got {getattr(self, name)}")


def _future_index(times: Sequence[int], i: int, horizon_s: float, min_s: float) -> int | None:
    """Index of the first frame at least ``horizon_s`` after frame i, else the last one if >= ``min_s`` ahead."""
    target = times[i] + int(horizon_s * 1e6)
    j = bisect.bisect_left(times, target, lo=i + 1)
    if j < len(times):
        return j
    j = len(times) - 1
    return j if j > i and (times[j] - times[i]) >= min_s * 1e6 else None


def _lateral_offset(f0: Frame, f1: Frame) -> tuple[float, float]:
    """(y offset in f0's ego frame in metres, |heading change| in degrees) from f0 to f1."""
    dx = f1.ego.position[0] - f0.ego.position[0]
    dy = f1.ego.position[1] - f0.ego.position[1]
    c, s = math.cos(f0.ego.heading), math.sin(f0.ego.heading)
    y = -s * dx + c * dy
    dh = (f1.ego.heading - f0.ego.heading + math.pi) % (2 * math.pi) - math.pi
    return y, abs(math.degrees(dh))


def _from_controls(f: Frame, cfg: LabelConfig) -> str:
    c = f.controls
    if c is None:
        return "IDLE"
    braking = c.brake_on or c.brake > 0.0
    if braking and f.ego.speed < cfg.stop_speed_mps:
        return "STOP"
    if braking:
        return "DC"
    if c.throttle >= cfg.throttle_on:
        return "AC"
    return "IDLE"


def meta_action_from_trajectory(frames: Sequence[Frame], i: int, cfg: LabelConfig | None = None) -> str:
    """The meta-action of ``frames[i]`` (frames of one episode in time order); see the module docstring."""
    cfg = cfg or LabelConfig()
    return _label(frames, [fr.timestamp_us for fr in frames], i, cfg)


def _label(frames: Sequence[Frame], times: Sequence[int], i: int, cfg: LabelConfig) -> str:
    f = frames[i]
    if cfg.prefer_source_label and f.meta_action is not None:
        if f.meta_action not in META_ACTIONS:
            raise LogError(f"meta_action {f.meta_action!r} is not one of {META_ACTIONS}",
                           record=f"{f.episode_id}/{f.index}", field="meta_action")
        return f.meta_action
    j = _future_index(times, i, cfg.lane_change_horizon_s, cfg.min_horizon_s)
    if j is not None:
        y, dh = _lateral_offset(f, frames[j])
        need = cfg.lane_change_offset_m * (0.5 if f.command in ("CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT") else 1.0)
        if abs(y) >= need and dh < cfg.max_lane_change_heading_deg:
            return "LCL" if y > 0 else "LCR"
    j = _future_index(times, i, cfg.speed_horizon_s, cfg.min_horizon_s)
    if j is None:
        return _from_controls(f, cfg)
    v0, v1 = f.ego.speed, frames[j].ego.speed
    dt = (times[j] - times[i]) / 1e6
    if v1 < cfg.stop_speed_mps:
        return "STOP"
    a = (v1 - v0) / dt
    if a >= cfg.accel_mps2:
        return "AC"
    if a <= -cfg.decel_mps2:
        return "DC"
    return "IDLE"


def label_episode(frames: Sequence[Frame], cfg: LabelConfig | None = None) -> list[str]:
    """Meta-actions of every frame of an episode."""
    cfg = cfg or LabelConfig()
    times = [fr.timestamp_us for fr in frames]
    return [_label(frames, times, i, cfg) for i in range(len(frames))]
