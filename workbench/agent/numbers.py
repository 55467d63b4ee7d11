"""The one place the slow system's numbers are rounded: D (:mod:`workbench.agent.facts_text`) and R (the rule
table) both call these, so every number R cites appears verbatim in D."""

from __future__ import annotations

import math
from typing import Protocol


class _Gapped(Protocol):
    gap_m: float


STANDSTILL_MPS = 0.5  # at or below it the ego stands: no time gap is defined, yielding holds the standstill


def fmt_m(x: float) -> str:
    return f"{x:.0f} m"


def fmt_mps(x: float) -> str:
    return f"{x:.1f} m/s"


def fmt_s(x: float) -> str:
    return f"{x:.1f} s"


def fmt_mps2(x: float) -> str:
    return f"{x:.1f} m/s²" if math.isfinite(x) else "more than any car can brake"


def stop_need(speed_mps: float, gap_m: float, margin_m: float) -> float:
    """Constant deceleration (m/s², rounded as D states it) that stops from ``speed_mps`` ``margin_m`` short of
    a gap of ``gap_m``."""
    room = gap_m - margin_m
    if speed_mps <= 0.05:
        return 0.0
    return round(speed_mps * speed_mps / (2 * room), 1) if room > 0 else math.inf


def time_gap_s(o: _Gapped, speed_mps: float) -> float | None:
    """Gap / ego speed (s, rounded as D states it); None when the ego (nearly) stands."""
    return round(o.gap_m / speed_mps, 1) if speed_mps > STANDSTILL_MPS else None
