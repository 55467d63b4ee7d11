"""The simulator's settings: :class:`SimConfig` (one simulated episode's settings) and :class:`EpisodeParams`
(the traffic of one episode, drawn from its seed), with the per-scenario ranges the parameters are drawn from.
Importable from :mod:`workbench.sim.highway` too."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from workbench.errors import ConfigError
from workbench.sim import SCENARIOS
from workbench.sim.view import EGO_PIXELS_PER_METRE, VIEWS, WORLD_DEFAULTS

RAMP_START_M = (30.0, 90.0)  # merge scenario: where on the on-ramp an ego that starts there is placed

# Per-scenario ranges the episode parameters are drawn from (speeds m/s). Diversity knobs, chosen so the
# highway / merge labels are not mostly IDLE: traffic density; ego target speeds mostly above the traffic's
# (23-25 m/s at reset), so the expert overtakes or brakes behind slower cars; 1-3 mid-episode target-speed
# changes in every scenario (AC / DC segments); the ego's MOBIL minimum acceleration gain (``lane_change_gain``, m/s²; stock
# 0.2, lower changes lane more eagerly); and hard-braking leaders (``SimConfig.hard_brake_prob``).
_SCENARIO_RANGES: dict[str, dict[str, Any]] = {
    "highway": {"vehicles": (8, 24), "density": (0.8, 1.6), "target_speed": (20.0, 32.0), "speed_delta": 5.0,
                "lanes": (3, 4), "lane_change_gain": (0.0, 0.1)},
    # merge: vehicles = other vehicles at reset, the stock 4 plus extras placed along the main road
    "merge": {"vehicles": (4, 10), "density": None, "target_speed": (20.0, 32.0), "speed_delta": 5.0,
              "lane_change_gain": (0.0, 0.1)},
    "roundabout": {"vehicles": None, "density": None, "target_speed": (5.0, 12.0), "speed_delta": 2.5,
                   "destinations": ("exs", "nxs", "wxs")},
    "intersection": {"vehicles": (4, 12), "density": None, "target_speed": (5.0, 12.0), "speed_delta": 2.5,
                     "destinations": ("o1", "o2", "o3")},
}


@dataclass
class SimConfig:
    """One simulated episode's settings (the per-episode traffic is drawn from the episode seed)."""

    scenario: str = "highway"  # highway | merge | roundabout | intersection
    steps: int = 40  # decision steps (frames) per episode, at most; an episode ends early on crash / off-road / road end
    policy_hz: int = 2  # decisions (= logged frames) per second
    sim_hz: int = 10  # simulation sub-steps per second
    view: str = "ego"  # ego: ego-centred, heading-up; world: highway-env's north-up world-fixed render
    # Image geometry: each None is the scenario's default (``BevView.for_scenario``): the ego view covers every
    # object D names (160 x 530 px on a lane road, 630 x 530 px at a junction, at 5 px/m), the world view is
    # 640 x 360 px. Left None here, not filled in, so one config serves every scenario of a collection.
    image_width: int | None = None  # px
    image_height: int | None = None  # px
    pixels_per_metre: float | None = None  # None: 5.0 (ego view) / 5.5 (world view)
    centering: tuple[float, float] | None = None  # ego position in the image (fractions); None: per view / scenario
    vehicles: int | None = None  # other vehicles at reset; None: drawn per episode (highway, merge, intersection)
    lanes: int | None = None  # highway lanes; None: drawn per episode
    density: float | None = None  # highway-env vehicles_density; None: drawn per episode (highway)
    speed_changes: bool = True  # 1-3 mid-episode changes of the speed limit (the expert's target speed)
    hard_brake_prob: float = 0.5  # chance an episode has its lead vehicle brake to a stop (highway, merge)
    object_radius_m: float = 60.0  # objects logged within this distance of the ego
    image_ext: str = ".png"
    deadlock_s: float = 5.0  # a stop this long with nothing to wait for ends the episode (end "deadlock")
    merge_ramp_prob: float = 0.5  # chance a merge episode starts the ego on the on-ramp (a forced merge)

    def __post_init__(self) -> None:
        if self.pixels_per_metre is None:
            self.pixels_per_metre = EGO_PIXELS_PER_METRE if self.view == "ego" else WORLD_DEFAULTS["pixels_per_metre"]

    def validate(self) -> None:
        if self.view not in VIEWS:
            raise ConfigError(f"sim.view {self.view!r} is not one of {VIEWS}")
        if self.deadlock_s <= 0 or not 0.0 <= self.merge_ramp_prob <= 1.0:
            raise ConfigError(f"sim.deadlock_s ({self.deadlock_s}) must be > 0 and sim.merge_ramp_prob "
                              f"({self.merge_ramp_prob}) in [0, 1]")
        if self.scenario not in SCENARIOS:
            raise ConfigError(f"sim.scenario {self.scenario!r} is not one of {SCENARIOS}")
        if self.steps < 1:
            raise ConfigError(f"sim.steps must be >= 1, got {self.steps}")
        if self.policy_hz < 1 or self.sim_hz < 1 or self.sim_hz % self.policy_hz:
            raise ConfigError(f"sim.sim_hz ({self.sim_hz}) must be a positive multiple of sim.policy_hz ({self.policy_hz})")
        if any(px is not None and px < 16 for px in (self.image_width, self.image_height)):
            raise ConfigError(f"sim image {self.image_width}x{self.image_height} is too small (>= 16 px each)")
        if self.pixels_per_metre <= 0:
            raise ConfigError(f"sim.pixels_per_metre must be > 0, got {self.pixels_per_metre}")
        if not 0.0 <= self.hard_brake_prob <= 1.0:
            raise ConfigError(f"sim.hard_brake_prob {self.hard_brake_prob} is outside [0, 1]")
        if (self.lanes is not None and self.lanes < 1) or (self.density is not None and self.density <= 0):
            raise ConfigError(f"sim.lanes ({self.lanes}) must be >= 1 and sim.density ({self.density}) > 0")
        if self.image_ext not in (".png", ".jpg"):
            raise ConfigError(f"sim.image_ext must be .png or .jpg, got {self.image_ext!r}")

    @property
    def substeps(self) -> int:
        return self.sim_hz // self.policy_hz


@dataclass
class EpisodeParams:
    """The traffic of one episode, drawn from its seed (logged in the episode's extras)."""

    seed: int
    vehicles: int | None
    density: float | None
    lanes: int | None
    ego_target_speed: float  # m/s
    speed_delta: float  # m/s per AC / DC decision
    destination: str | None
    hard_brake_step: int | None  # from this decision step, the first vehicle ahead of the ego brakes to a stop
    speed_changes: list[tuple[int, float]] = field(default_factory=list)  # (step, new expert target speed m/s)
    lane_change_gain: float | None = None  # the ego's MOBIL LANE_CHANGE_MIN_ACC_GAIN (m/s²); None: stock 0.2
    ramp_start_m: float | None = None  # merge: the ego starts this far along the on-ramp; None: on the main road

    @classmethod
    def draw(cls, cfg: SimConfig, seed: int) -> EpisodeParams:
        rng = np.random.default_rng(seed)
        r = _SCENARIO_RANGES[cfg.scenario]
        vehicles = cfg.vehicles
        if vehicles is None and r["vehicles"] is not None:
            vehicles = int(rng.integers(r["vehicles"][0], r["vehicles"][1] + 1))
        density = float(rng.uniform(*r["density"])) if r.get("density") else None
        lanes = int(rng.integers(r["lanes"][0], r["lanes"][1] + 1)) if r.get("lanes") else None
        # fixed settings (a preset such as DiLu's) replace the draws; the draws still run, so every other
        # parameter of a seed is the same as without them
        density = cfg.density if cfg.density is not None else density
        lanes = cfg.lanes if cfg.lanes is not None else lanes
        target = float(rng.uniform(*r["target_speed"]))
        dest = str(rng.choice(r["destinations"])) if r.get("destinations") else None
        hard = None
        if cfg.scenario in ("highway", "merge") and rng.uniform() < cfg.hard_brake_prob and cfg.steps > 4:
            hard = int(rng.integers(2, max(3, cfg.steps // 2)))
        # Speed-limit changes mid-episode give the expert real AC / DC segments besides car following.
        changes = []
        if cfg.steps >= 8:
            for _ in range(int(rng.integers(1, 4))):
                changes.append((int(rng.integers(2, cfg.steps)), round(float(rng.uniform(*r["target_speed"])), 3)))
        if not cfg.speed_changes:
            changes = []
        gain = round(float(rng.uniform(*r["lane_change_gain"])), 4) if r.get("lane_change_gain") else None
        ramp = None  # drawn last, so the other draws do not depend on it
        if cfg.scenario == "merge" and rng.uniform() < cfg.merge_ramp_prob:
            ramp = round(float(rng.uniform(*RAMP_START_M)), 3)
        return cls(seed=seed, vehicles=vehicles, density=density, lanes=lanes, ego_target_speed=round(target, 3),
                   speed_delta=float(r["speed_delta"]), destination=dest, hard_brake_step=hard,
                   speed_changes=sorted(changes), lane_change_gain=gain, ramp_start_m=ramp)
