"""nuScenes CAN bus expansion: load ``scene-XXXX_vehicle_monitor.json`` and align it to sample timestamps.

``vehicle_monitor`` messages (2 Hz; units from nuscenes-devkit ``python-sdk/nuscenes/can_bus/README.md``):
``utime`` µs (the sample clock), ``vehicle_speed`` km/h, ``steering`` steering-wheel angle in degrees (about ±780),
``brake`` brake pressure in bar (0–126), ``brake_switch`` 1 = not pressed, 2 = pressed, 3 = confirmed pressed
(4 also occurs in the data), ``throttle`` pedal position 0–1000.

Alignment (:func:`align`): continuous values (speed, steering, brake pressure, throttle) are interpolated linearly
between the two messages around a timestamp; switches (``brake_switch``) take the nearest message. A timestamp
whose nearest message is more than ``max_gap_s`` (default 0.5 s) away gets no values and is reported.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.errors import LogError
from workbench.logs.base import read_json_list
from workbench.logs.schema import Controls

#: Scenes without CAN bus data, from nuscenes-devkit ``python-sdk/nuscenes/can_bus/can_bus_api.py``
#: (``NuScenesCanBus.can_blacklist``, "Define blacklist for scenes without CAN bus data"; devkit 1.2.0).
CAN_BLACKLIST: frozenset[int] = frozenset({
    161, 162, 163, 164, 165, 166, 167, 168, 170, 171, 172, 173, 174, 175, 176, 309, 310, 311, 312, 313, 314,
})
#: Scenes the same file warns "does not have any vehicle_monitor messages" (``get_messages``).
VEHICLE_MONITOR_MISSING: frozenset[int] = frozenset({419})

REQUIRED_FIELDS = ("utime", "vehicle_speed", "steering", "brake", "brake_switch", "throttle")
SWITCHES = ("brake_switch",)
_RANGES = {"steering": (-800.0, 800.0), "brake": (0.0, 200.0), "throttle": (0.0, 1000.0),
           "vehicle_speed": (-50.0, 300.0), "brake_switch": (0.0, 4.0)}


def scene_number(scene_name: str) -> int | None:
    """``"scene-0061"`` -> 61; None for names without the nuScenes ``scene-NNNN`` form (Lyft)."""
    tail = scene_name.rsplit("-", 1)[-1]
    return int(tail) if scene_name.startswith("scene-") and tail.isdigit() else None


def is_blacklisted(scene_name: str) -> bool:
    """True for scenes the devkit lists as having no (vehicle_monitor) CAN data."""
    n = scene_number(scene_name)
    return n is not None and (n in CAN_BLACKLIST or n in VEHICLE_MONITOR_MISSING)


@dataclass
class VehicleMonitor:
    """The vehicle_monitor messages of one scene as arrays sorted by ``utime`` (µs)."""

    utime: np.ndarray  # int64 µs
    values: dict[str, np.ndarray]  # field -> float64 array, same length as utime
    file: str = ""
    warnings: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.utime)


def find_file(can_bus_root: str | Path, scene_name: str) -> Path | None:
    """``<root>/scene-XXXX_vehicle_monitor.json`` or ``<root>/can_bus/...`` (the layout of ``can_bus.zip``)."""
    root = Path(can_bus_root)
    for p in (root / f"{scene_name}_vehicle_monitor.json", root / "can_bus" / f"{scene_name}_vehicle_monitor.json"):
        if p.is_file():
            return p
    return None


def load_vehicle_monitor(path: str | Path) -> VehicleMonitor:
    """Load and validate one vehicle_monitor JSON (a list of message objects).

    Raises LogError naming the file, the message index and the field for missing / non-numeric / out-of-range
    values. Messages out of time order are sorted (a warning is recorded); duplicate ``utime`` keep the first."""
    path = Path(path)
    data = read_json_list(path, "CAN message file")
    if not data:
        raise LogError("no vehicle_monitor messages", file=str(path))
    cols: dict[str, list[float]] = {k: [] for k in REQUIRED_FIELDS}
    for i, msg in enumerate(data):
        if not isinstance(msg, dict):
            raise LogError("message is not an object", file=str(path), record=i)
        for k in REQUIRED_FIELDS:
            if k not in msg:
                raise LogError("missing field", file=str(path), record=i, field=k)
            v = msg[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise LogError(f"not a finite number: {v!r}", file=str(path), record=i, field=k)
            lo_hi = _RANGES.get(k)
            if lo_hi is not None and not lo_hi[0] <= v <= lo_hi[1]:
                raise LogError(f"value {v} outside the plausible range {lo_hi}", file=str(path), record=i, field=k)
            cols[k].append(float(v))
    utime = np.asarray([int(u) for u in cols.pop("utime")], dtype=np.int64)
    warnings: list[str] = []
    order = np.argsort(utime, kind="stable")
    if np.any(np.diff(utime) <= 0):
        n_back = int(np.sum(np.diff(utime) < 0))
        n_dup = len(utime) - len(np.unique(utime))
        first = int(np.flatnonzero(np.diff(utime) <= 0)[0]) + 1
        warnings.append(f"messages not in time order ({n_back} steps back, {n_dup} duplicate utime, first at message "
                        f"{first}: utime {int(utime[first])} after {int(utime[first - 1])}); sorted, first of each "
                        "duplicate kept")
    utime = utime[order]
    keep = np.concatenate([[True], np.diff(utime) > 0])
    values = {k: np.asarray(v, dtype=float)[order][keep] for k, v in cols.items()}
    return VehicleMonitor(utime=utime[keep], values=values, file=str(path), warnings=tuple(warnings))



def controls_from_can(v: dict[str, float], *, steer_sign: float, steer_deg_full_scale: float,
                      brake_pressure_full_scale: float, brake_pressure_threshold: float) -> Controls:
    """Schema controls of one aligned ``vehicle_monitor`` sample (the one conversion every CAN-bus reader uses):
    steer = steer_sign * wheel degrees / full scale in [-1, 1] (schema steer is + right, nuScenes degrees + left),
    throttle = throttle / 1000, brake = bar / full scale in [0, 1], brake_on = switch >= 2 or bar > threshold."""
    bar = v["brake"]
    return Controls(
        steer=float(np.clip(steer_sign * v["steering"] / steer_deg_full_scale, -1.0, 1.0)),
        throttle=float(np.clip(v["throttle"] / 1000.0, 0.0, 1.0)),
        brake=float(np.clip(bar / brake_pressure_full_scale, 0.0, 1.0)),
        brake_on=bool(v["brake_switch"] >= 2 or bar > brake_pressure_threshold))


@dataclass
class Aligned:
    """CAN values at the requested timestamps; rows with ``ok`` False had no message within ``max_gap_s``."""

    ok: np.ndarray  # (T,) bool
    gap_s: np.ndarray  # (T,) s to the nearest message
    values: dict[str, np.ndarray]  # field -> (T,), NaN where not ok


def align(vm: VehicleMonitor, timestamps_us: Sequence[int] | np.ndarray, max_gap_s: float = 0.5) -> Aligned:
    """Vehicle-monitor values at ``timestamps_us`` (µs): linear interpolation of continuous fields, nearest
    message for switches, clamped to the first/last message outside the covered range (when still within
    ``max_gap_s``)."""
    t = np.asarray(timestamps_us, dtype=np.int64)
    u = vm.utime
    idx = np.searchsorted(u, t)  # u[idx-1] < t <= u[idx]
    lo = np.clip(idx - 1, 0, len(u) - 1)
    hi = np.clip(idx, 0, len(u) - 1)
    d_lo, d_hi = np.abs(t - u[lo]), np.abs(u[hi] - t)
    nearest = np.where(d_lo <= d_hi, lo, hi)
    gap_s = np.minimum(d_lo, d_hi) / 1e6
    ok = gap_s <= max_gap_s
    span = (u[hi] - u[lo]).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(span > 0, (t - u[lo]) / span, 0.0)
    w = np.clip(w, 0.0, 1.0)
    out: dict[str, np.ndarray] = {}
    for k, v in vm.values.items():
        if k in SWITCHES:
            val = v[nearest]
        else:
            val = v[lo] * (1 - w) + v[hi] * w
        out[k] = np.where(ok, val, np.nan)
    return Aligned(ok=ok, gap_s=gap_s, values=out)
