"""The neighbour lanes' facts (``agent.facts``' "adjacent lane"): what is beside, ahead of and behind the ego
there, the vehicle two lanes over that may move into the same lane, and whether a lane change may enter it."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from workbench.agent.lanes import KIND_BLOCKED, beyond_lane_exists, lane_exists, lane_kind
from workbench.agent.numbers import fmt_m, fmt_s, time_gap_s
from workbench.agent.vocabulary import OBSTACLES, VRUS
from workbench.logs.schema import Frame

if TYPE_CHECKING:
    from workbench.agent.facts import FactsConfig, ObjectFact


@dataclass
class LaneFacts:
    side: str  # left | right
    exists: bool | None  # None: unknown
    ahead: ObjectFact | None = None
    behind: ObjectFact | None = None
    beside: ObjectFact | None = None
    beyond: ObjectFact | None = None  # a vehicle two lanes over, level with the ego (module docstring)
    free: bool = False
    blocked_by: str = ""  # why it is not free (text stated in D)
    ahead_time_gap_s: float | None = None  # gap to ``ahead`` / ego speed (None when the ego nearly stands)
    kind: str | None = None  # acceleration | oncoming | closed (module docstring); None: an ordinary lane, or none
    ends_m: float | None = None  # an acceleration lane: where it ends, m ahead


def lane_facts(side: str, objs: list[ObjectFact], frame: Frame, cfg: FactsConfig) -> LaneFacts:
    """The :class:`LaneFacts` of the ``side`` lane from the frame's object facts ``objs``."""
    kind, ends = lane_kind(side, frame.extras)
    if kind == "oncoming":  # its vehicles are the oncoming ones on that side, within the neighbour lane
        mine = [o for o in objs if o.lane == "oncoming" and (o.y_m > 0) == (side == "left")
                and abs(o.y_m) <= cfg.adjacent_lane_m]
    else:
        mine = [o for o in objs if o.lane == f"{side}_lane"]
    exists = True if kind else lane_exists(side, frame.extras, bool(mine))
    lf = LaneFacts(side, exists, kind=kind, ends_m=ends)
    ahead = [o for o in mine if o.position == "ahead" and o.gap_m <= cfg.range_ahead_m]
    behind = [o for o in mine if o.position == "behind" and o.gap_m <= cfg.range_behind_m]
    beside = [o for o in mine if o.position == "beside"]
    lf.ahead = min(ahead, key=lambda o: o.gap_m) if ahead else None
    lf.behind = min(behind, key=lambda o: o.gap_m) if behind else None
    lf.beside = beside[0] if beside else None
    v = round(max(frame.ego.speed, 0.0), 1)
    lf.ahead_time_gap_s = time_gap_s(lf.ahead, v) if lf.ahead is not None else None
    need_front = float(round(max(cfg.lc_min_gap_m, cfg.lc_front_time_gap_s * v)))
    if kind:
        lf.blocked_by = KIND_BLOCKED[kind].format(ends=fmt_m(ends) if ends is not None else "a few metres")
    elif exists is not True:
        lf.blocked_by = "it is not known to exist" if exists is None else "there is no such lane"
    elif lf.beside is not None:
        lf.blocked_by = f"{lf.beside.phrase()}"
    elif lf.ahead is not None and (lf.ahead.gap_m < need_front or (lf.ahead.ttc_s or math.inf) < cfg.lc_ttc_s):
        lf.blocked_by = f"the gap ahead is under {fmt_m(need_front)} or closes within {fmt_s(cfg.lc_ttc_s)}"
    elif lf.behind is not None and (lf.behind.gap_m < cfg.lc_min_gap_m or (lf.behind.ttc_s or math.inf) < cfg.lc_ttc_s):
        lf.blocked_by = f"the gap behind is under {fmt_m(cfg.lc_min_gap_m)} or closes within {fmt_s(cfg.lc_ttc_s)}"
    # The lane beyond is weighed (and named) only when it decides: a lane not free already needs no more reasons.
    if exists is True and not kind and not lf.blocked_by:
        lf.beyond = beyond_vehicle(side, objs, frame, cfg, need_front)
        if lf.beyond is not None:
            lf.blocked_by = f"{lf.beyond.phrase()} may move into it too"
    lf.free = exists is True and not lf.blocked_by
    return lf


def beyond_vehicle(side: str, objs: list[ObjectFact], frame: Frame, cfg: FactsConfig, need_front_m: float) -> ObjectFact | None:
    """The vehicle two lanes over on ``side`` level with the ego (module docstring), marked ``{side}_beyond``;
    None when that lane is not known from the lane index or nothing is level there."""
    if not beyond_lane_exists(side, frame.extras):
        return None
    sign = 1 if side == "left" else -1
    level = [o for o in objs if o.lane == "other" and cfg.adjacent_lane_m < sign * o.y_m <= cfg.beyond_lane_m
             and not o.stopped and o.category not in OBSTACLES and o.category not in VRUS
             and (o.position == "beside" or (o.position == "ahead" and o.gap_m < need_front_m)
                  or (o.position == "behind" and o.gap_m < cfg.lc_min_gap_m))]
    if not level:
        return None
    o = min(level, key=lambda o: o.gap_m)
    o.lane = f"{side}_beyond"
    return o
