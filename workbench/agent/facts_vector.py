"""The scene facts as a fixed-length numeric vector (``FACT_FEATURES``), for the classifiers of the memory build's
quality check (``builders.memory.quality``): the facts and the derived quantities the rule table thresholds on."""

from __future__ import annotations

import math

from workbench.agent.facts import STANDSTILL_MPS
from workbench.agent.vocabulary import VRUS
from workbench.logs.schema import NAV_COMMANDS

FACT_FEATURES: tuple[str, ...] = (
    "speed_mps", "limit_known", "over_limit_mps", "lead", "lead_gap_m", "lead_closing_mps", "lead_time_gap_s",
    "lead_ttc_s", "lead_stopped", "lead_speed_mps", "lead_below_target_mps", "obstacle", "obstacle_gap_m",
    "obstacle_time_gap_s", "stop_need_mps2", "left_exists", "left_free",
    "right_exists", "right_free", "left_ahead_gap_m", "left_ahead_speed_mps", "right_ahead_gap_m",
    "right_ahead_speed_mps", "left_gain_mps", "left_gain_m", "right_gain_mps", "right_gain_m", "crossing_conflict_s",
    "oncoming_conflict_s", "light_red", "light_need_mps2",
    *(f"cmd_{c}" for c in NAV_COMMANDS),
    # Derived quantities the rule table thresholds on (so a classifier's splits can mirror its predicates).
    "time_to_stop_s", "conflict_s", "conflict_minus_stop_s", "obstacle_vru", "obstacle_blocking",
    "left_better", "right_better", "right_ahead_time_gap_s", "right_ahead_below_target_mps", "light_yellow",
    "light_stop_sign", "lead_pulling_away", "lane_change_under_way")
_BIG = 999.0


def facts_vector(d: dict) -> list[float]:
    """A fixed-length numeric vector (``FACT_FEATURES``) of a ``SceneFacts.to_dict()`` (for classifiers)."""
    def fin(x):
        return _BIG if x is None or not math.isfinite(x) else float(min(x, _BIG))

    v = d["ego_speed_mps"]
    lim = d["speed_limit_mps"]
    lead, obs = d["lead"], d["obstacle"]

    def ttc(o):
        ok = o and o["closing_mps"] > 0.1 and o["position"] != "beside"
        return round(o["gap_m"] / o["closing_mps"], 1) if ok else None

    def gap_s(o):  # time_gap_s on an object's dict
        return round(o["gap_m"] / v, 1) if o and v > STANDSTILL_MPS else None

    def lane(side):
        lf = d[side]
        a = lf["ahead"]
        return [float(lf["exists"] is True), float(lf["free"]), fin(a["gap_m"] if a else None),
                fin(a["speed_mps"] if a else None)]
    left, right = lane("left"), lane("right")

    def gain(side):  # how much faster / farther the target lane's vehicle ahead is than the lead (overtaking)
        a = d[side]["ahead"]
        if lead is None:
            return [0.0, 0.0]
        return [_BIG if a is None else a["speed_mps"] - lead["speed_mps"], _BIG if a is None else a["gap_m"] - lead["gap_m"]]
    conflicts = [o["conflict_ttc_s"] for o in d["crossing"] if o["conflict_ttc_s"] is not None]
    onc = [o["conflict_ttc_s"] for o in d["oncoming"] if o["conflict_ttc_s"] is not None]
    light = d["light"]
    target = lim if lim is not None else v
    # SceneFacts.nearest_conflict, what the yield rows weigh: crossing, oncoming, the neighbour lanes' vehicles
    # leaving their lane and stationary ones in the path, not one closing from behind
    weighed = [o for o in d["crossing"] + d["oncoming"] + d["stationary"]
               + [d[side][k] for side in ("left", "right") for k in ("beside", "ahead", "behind")]
               if o is not None and o["conflict_ttc_s"] is not None and o["position"] != "behind"]
    conflict = min(o["conflict_ttc_s"] for o in weighed) if weighed else None
    stop_s = v / d["max_brake_mps2"]

    def better(side):  # rule_predicates._better: the target lane's vehicle ahead is faster or farther than the lead
        a = d[side]["ahead"]
        return float(lead is not None and (a is None or a["speed_mps"] >= lead["speed_mps"] + 1.0
                                           or a["gap_m"] >= lead["gap_m"] + 10.0))
    ra = d["right"]["ahead"]
    state = light["state"] if light else None
    derived = [stop_s, fin(conflict), fin(conflict - stop_s if conflict is not None else None),
               float(bool(obs and obs["category"] in VRUS)), float(bool(obs and obs["category"] not in VRUS)),
               better("left"), better("right"), fin(gap_s(ra)),
               (target - ra["speed_mps"]) if ra else -_BIG, float(state == "yellow"), float(state == "stop"),
               float(bool(lead and lead["closing_mps"] <= -1.0)), float(d.get("lane_change_under_way", 0))]
    return [v, float(lim is not None), (v - lim) if lim is not None else 0.0, float(lead is not None),
            fin(lead["gap_m"] if lead else None), lead["closing_mps"] if lead else 0.0,
            fin(gap_s(lead)), fin(ttc(lead)), float(bool(lead and lead["stopped"])),
            fin(lead["speed_mps"] if lead else None), ((lim if lim is not None else v) - lead["speed_mps"]) if lead else -_BIG,
            float(obs is not None), fin(obs["gap_m"] if obs else None),
            fin(gap_s(obs)), fin(d["stop_need_mps2"]),
            left[0], left[1], right[0], right[1], left[2], left[3], right[2], right[3], *gain("left"), *gain("right"),
            fin(min(conflicts) if conflicts else None), fin(min(onc) if onc else None),
            float(bool(light and light["state"] in ("red", "yellow", "stop"))), fin(light["stop_need_mps2"] if light else None),
            *(float(d["command"] == c) for c in NAV_COMMANDS), *derived]
