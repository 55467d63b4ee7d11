"""``stats.json`` of a collection: label histograms per scenario and overall, episode ends (deadlocks included),
and the steer chance level a contrastive encoder's ACT retrieval would score at random.

Steer chance level (``act_chance_level``): the mean over query frames of the share of frames from *other*
episodes whose steer is within :data:`ACT_STEER_TOLERANCE` of the query's, i.e. the expected P@1 of a
random retrieval when "same action" means |Δsteer| < 0.04. Lower is a harder, more useful retrieval task.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from workbench.fileio import write_json_atomic
from workbench.logs.native import EPISODE_FILE, FRAMES_FILE, finished_episode_dirs
from workbench.logs.schema import META_ACTIONS, Controls

STATS_FILE = "stats.json"
STEER_BINS = (-1.0, -0.1, -0.02, -0.005, 0.005, 0.02, 0.1, 1.0)
BRAKE_BINS = (0.0, 1e-6, 0.1, 0.3, 0.6, 1.0)
ACT_STEER_TOLERANCE = 0.04


def _hist(values: list[float], edges: tuple[float, ...]) -> dict[str, int]:
    counts, _ = np.histogram(np.clip(values, edges[0], edges[-1]), bins=np.array(edges))
    return {f"[{edges[i]:g},{edges[i + 1]:g})": int(c) for i, c in enumerate(counts)}


def _within(sorted_values: np.ndarray, queries: np.ndarray, tol: float) -> np.ndarray:
    """For each query, how many of ``sorted_values`` lie strictly within ``tol`` of it."""
    return (np.searchsorted(sorted_values, queries + tol, "left")
            - np.searchsorted(sorted_values, queries - tol, "right"))


def act_chance_level(steer_by_episode: list[list[float]], tol: float = ACT_STEER_TOLERANCE) -> float | None:
    """Mean over frames of the share of other-episode frames with |Δsteer| < ``tol`` (None: under 2 episodes)."""
    eps = [np.asarray(s, dtype=float) for s in steer_by_episode if len(s)]
    if len(eps) < 2:
        return None
    every = np.sort(np.concatenate(eps))
    shares = []
    for s in eps:
        other = _within(every, s, tol) - _within(np.sort(s), s, tol)
        shares.append(other / (len(every) - len(s)))
    return round(float(np.concatenate(shares).mean()), 4)


def _new() -> dict[str, Any]:
    return {"episodes": 0, "frames": 0, "crashed": 0, "steer": [], "brake": [], "meta_action": Counter(),
            "command": Counter(), "end": Counter(), "policy": Counter(), "steer_by_episode": []}


def _summary(s: dict[str, Any]) -> dict[str, Any]:
    n = max(1, s["frames"])
    return {"episodes": s["episodes"], "frames": s["frames"], "crashed_frames": s["crashed"],
            "deadlocks": s["end"].get("deadlock", 0), "blocked": s["end"].get("blocked", 0), "end": dict(sorted(s["end"].items())),
            "policy": dict(sorted(s["policy"].items())),
            "steer": _hist(s["steer"], STEER_BINS), "brake": _hist(s["brake"], BRAKE_BINS),
            "meta_action": {a: s["meta_action"].get(a, 0) for a in META_ACTIONS},
            "meta_action_share": {a: round(s["meta_action"].get(a, 0) / n, 4) for a in META_ACTIONS},
            "command": dict(sorted(s["command"].items(), key=lambda kv: str(kv[0]))),
            "act_chance_level": act_chance_level(s["steer_by_episode"])}


def collection_stats(out_dir: str | Path) -> dict[str, Any]:
    """Histograms per scenario, and over the whole collection under ``"all"``, of the finished episodes."""
    per: dict[str, dict[str, Any]] = {}
    total = _new()
    for d in finished_episode_dirs(out_dir):
        meta = json.loads((d / EPISODE_FILE).read_text())
        ex = meta.get("extras") or {}
        s = per.setdefault(meta.get("map_name", "?"), _new())
        steer: list[float] = []
        with open(d / FRAMES_FILE) as fh:
            for line in fh:
                f = json.loads(line)
                c = f.get("controls") or Controls().to_dict()
                steer.append(c["steer"])
                for acc in (s, total):
                    acc["frames"] += 1
                    acc["brake"].append(c["brake"])
                    acc["meta_action"][f.get("meta_action")] += 1
                    acc["command"][f.get("command")] += 1
                    acc["crashed"] += bool(f.get("crashed"))
        for acc in (s, total):
            acc["episodes"] += 1
            acc["steer"].extend(steer)
            acc["steer_by_episode"].append(steer)
            acc["end"][ex.get("end", "?")] += 1
            acc["policy"][ex.get("policy", "?")] += 1
    out = {sc: _summary(s) for sc, s in sorted(per.items())}
    if per:
        out["all"] = _summary(total)
    return out


def format_stats(stats: dict[str, Any]) -> str:
    lines = []
    for sc, s in stats.items():
        lines.append(f"{sc}: {s['episodes']} episodes, {s['frames']} frames, {s['crashed_frames']} crashed frames, "
                     f"{s['deadlocks']} deadlocks, {s['blocked']} blocked by a wreck, ACT chance level {s['act_chance_level']}")
        for key in ("meta_action", "steer", "brake", "command", "end", "policy"):
            lines.append(f"  {key:<11} " + "  ".join(f"{k}:{v}" for k, v in s[key].items()))
    return "\n".join(lines)


def write_stats(out_dir: str | Path) -> dict[str, Any]:
    stats = collection_stats(out_dir)
    write_json_atomic(Path(out_dir) / STATS_FILE, stats)
    return stats
