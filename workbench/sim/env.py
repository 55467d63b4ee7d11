"""The closed-loop environment the runner drives: ``reset(seed) -> Observation``, ``step(action) -> (Observation, Events)``.

Actions: a meta-action (``AC`` -> FASTER, ``DC`` -> SLOWER, ``LCL`` -> LANE_LEFT, ``LCR`` -> LANE_RIGHT,
``IDLE``, and ``STOP`` = target speed 0 reached with at most 6 m/s² of braking), ``"EXPERT"`` (the ego's
IDM + MOBIL drives this interval), or a :class:`ContinuousAction` (steer normalised [-1, 1], +right;
acceleration m/s²) for PID controllers. Every action is bounded to [-6, +3] m/s².

The observation's ``frame`` has the same fields as a logged frame (``cameras["BEV"]`` with an empty
``image_path``; the pixels are ``observation.image``), without controls or meta-action; those describe
the interval just executed and come back in :class:`Events`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from workbench.logs.schema import Controls, Frame
from workbench.sim.highway import ContinuousAction, HighwaySim, SimConfig, StepRecord
from workbench.sim.highway_scene import snapshot_frame
from workbench.sim.labels import label_frame

__all__ = ["ClosedLoopEnv", "ContinuousAction", "Events", "Observation"]


@dataclass
class Observation:
    frame: Frame
    image: np.ndarray  # H×W×3 uint8 RGB, top-down

    @property
    def ego(self):
        return self.frame.ego

    @property
    def objects(self):
        return self.frame.objects


@dataclass
class Events:
    collision: bool
    off_road: bool
    done: bool  # collision, off-road, end of road, deadlock, blocked route or ``max_steps`` reached
    reason: str  # "", "collision", "off_road", "road_end", "deadlock", "blocked", "max_steps"
    step: int  # decision steps taken so far
    controls: Controls  # what the ego did over the interval (logging rules)
    meta_action: str  # the label of the interval (logging rules, without the logs' look-ahead), whatever was commanded
    extras: dict[str, Any] = field(default_factory=dict)
    record: StepRecord | None = None  # the raw interval measurements the labels come from


class ClosedLoopEnv:
    """A highway-env scenario behind the workbench's frame fields. ``max_steps`` defaults to ``config.steps``.

    ``timings`` (seconds; None: not measured) accumulates ``render``, ``observe`` and ``simulate``, for
    ``workbench bench collect``. ``controller``: tracks the meta-actions' targets instead of highway-env's
    controllers (``EgoVehicle.controller``, e.g. ``runner.control.PIDControl``; reset each episode)."""

    def __init__(self, scenario: str | None = None, config: SimConfig | None = None, *, max_steps: int | None = None,
                 sim: HighwaySim | None = None, controller: Any = None):
        cfg = config or SimConfig(scenario=scenario or "highway")
        if scenario is not None and cfg.scenario != scenario:
            raise ValueError(f"scenario {scenario!r} disagrees with config.scenario {cfg.scenario!r}")
        self.config = cfg
        self.sim = sim if sim is not None else HighwaySim(cfg)  # ``sim``: an existing simulation of this config
        self.max_steps = max_steps if max_steps is not None else cfg.steps
        self.episode_id = ""
        self._period_us = 1_000_000 // cfg.policy_hz
        self.timings: dict[str, float] | None = None
        self.controller = controller

    def observe(self) -> Observation:
        """The current state (what :meth:`reset` and :meth:`step` return)."""
        t0 = time.perf_counter()
        image = self.sim.render()
        t1 = time.perf_counter()
        snap = self.sim.observe(image=False)
        snap.image = image
        frame = snapshot_frame(self.episode_id, self.sim.step_index, self.sim.step_index * self._period_us, snap)
        if self.timings is not None:
            self.timings["render"] = self.timings.get("render", 0.0) + t1 - t0
            self.timings["observe"] = self.timings.get("observe", 0.0) + time.perf_counter() - t1
        return Observation(frame=frame, image=image)

    def reset(self, seed: int, episode_id: str | None = None) -> Observation:
        self.sim.reset(int(seed))
        if self.controller is not None:
            self.controller.reset()
            self.sim.ego.controller = self.controller
        self.episode_id = episode_id or f"{self.config.scenario}-closed-loop-{int(seed)}"
        return self.observe()

    def step(self, action: str | ContinuousAction, *, observe: bool = True) -> tuple[Observation | None, Events]:
        """Run one decision interval. ``observe=False``: no observation (None; :meth:`observe` gives it later),
        so a recorder does not render a frame it will not log."""
        if self.sim.params is None:
            raise RuntimeError("call reset(seed) before step()")
        t0 = time.perf_counter()
        rec = self.sim.advance(action)
        if self.timings is not None:
            self.timings["simulate"] = self.timings.get("simulate", 0.0) + time.perf_counter() - t0
        obs = self.observe() if observe else None
        scratch = Frame(episode_id=self.episode_id, index=0, timestamp_us=0)
        label_frame(scratch, rec, action)
        collision, off_road = bool(self.sim.ego.crashed), not self.sim.ego.on_road
        reason = ("collision" if collision else "off_road" if off_road else rec.end_reason
                  or ("max_steps" if self.sim.step_index >= self.max_steps else ""))
        return obs, Events(collision=collision, off_road=off_road, done=bool(reason), reason=reason,
                           step=self.sim.step_index, controls=scratch.controls, meta_action=scratch.meta_action,
                           extras=scratch.extras, record=rec)

    def close(self) -> None:
        self.sim.close()

    def __enter__(self) -> ClosedLoopEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
