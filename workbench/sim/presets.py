"""Named scenario presets: a simulator scenario with fixed traffic settings, for protocols of other papers.

``dilu``, ``dilu-l5d2.5``, ``dilu-l5d3``: DiLu's highway-env setting (Wen et al., ICLR 2024): ``highway-v0``
with 4 lanes and vehicle density 2.0 (5 lanes and 2.5 / 3.0 for the harder two), 15 other vehicles, IDM traffic,
discrete meta-actions; an episode succeeds after 30 decisions without a collision. Our loop decides at 2 Hz
(DiLu's at 1 Hz), so 30 decisions are 15 simulated seconds. No scripted hard braking of the lead and no mid-episode
speed-limit change: DiLu's traffic is plain IDM.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from workbench.errors import ConfigError
from workbench.sim import SCENARIOS
from workbench.sim.highway_config import SimConfig

_DILU = {"scenario": "highway", "vehicles": 15, "hard_brake_prob": 0.0, "speed_changes": False, "steps": 30}
SCENARIO_PRESETS: dict[str, dict[str, Any]] = {
    "dilu": {**_DILU, "lanes": 4, "density": 2.0},
    "dilu-l5d2.5": {**_DILU, "lanes": 5, "density": 2.5},
    "dilu-l5d3": {**_DILU, "lanes": 5, "density": 3.0},
}
#: every name ``--scenario`` takes
SCENARIO_NAMES: tuple[str, ...] = (*SCENARIOS, *SCENARIO_PRESETS)


def sim_config(name: str, **overrides: Any) -> SimConfig:
    """The :class:`SimConfig` of a scenario or preset name; ``overrides`` (e.g. ``steps``) apply to a plain
    scenario, and to a preset only where it fixes nothing (a preset's ``steps`` is its protocol's)."""
    if name in SCENARIO_PRESETS:
        fixed = SCENARIO_PRESETS[name]
        cfg = SimConfig(**{**{k: v for k, v in overrides.items() if k not in fixed}, **fixed})
    elif name in SCENARIOS:
        cfg = SimConfig(scenario=name, **overrides)
    else:
        raise ConfigError(f"scenario {name!r} is not one of {list(SCENARIO_NAMES)}")
    cfg.validate()
    return cfg


def preset_record(name: str, cfg: SimConfig) -> dict[str, Any]:
    """What results.json keeps of a scenario: its name, preset (or None) and the simulator settings."""
    return {"name": name, "preset": name if name in SCENARIO_PRESETS else None,
            "sim": {k: v for k, v in dataclasses.asdict(cfg).items()
                    if k in ("scenario", "steps", "policy_hz", "vehicles", "lanes", "density", "hard_brake_prob",
                             "speed_changes")}}
