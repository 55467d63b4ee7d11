"""Reflection rounds (``workbench drive … --rounds N``): learning from one's own failures, on the same seeds.

Round 0 is the ordinary drive. In each round r = 1 … N, a configuration with reflection on re-drives every seed
whose latest episode failed: the slow system reflected on that failure into the run's memory log (verified
corrections only, ``runner.reflect``), so the re-drive retrieves what it wrote. The last round re-drives the
passing seeds too, to show that the grown memory broke none of them. Configurations without reflection have no
rounds (their memory does not grow).

``results.json["rounds"]``: one entry per configuration and round, ``{"config", "round", "episodes" (driven in
that round), "success_rate" (over every seed, each at its latest episode), "failed_seeds", "fixed_seeds" (failed
before this round, pass now), "broken_seeds" (passed before, fail now), "appended" (memories written in the
round)}``.
"""

from __future__ import annotations


def round_key(name: str, index: int, round_: int) -> str:
    return f"{name}/{index}" if round_ == 0 else f"{name}/r{round_}/{index}"


def latest(records: list[dict], name: str, before: int) -> dict[int, dict]:
    """Task index -> the config's latest episode from rounds below ``before``."""
    out: dict[int, dict] = {}
    for r in records:
        rd = r.get("round", 0)
        if r["config"] == name and rd < before and (r["index"] not in out or out[r["index"]].get("round", 0) < rd):
            out[r["index"]] = r
    return out


def round_tasks(records: list[dict], name: str, tasks: list[dict], round_: int, last: bool) -> list[dict]:
    """The tasks round ``round_`` re-drives: the seeds failing at their latest episode (every seed in the last
    round)."""
    status = latest(records, name, round_)
    return [t for t in tasks if t["index"] in status and (last or not status[t["index"]]["success"])]


def summarize_rounds(records: list[dict], names: list[str], rounds: int) -> list[dict]:
    """The ``rounds`` entries of results.json (module docstring) for the configurations that had rounds."""
    out = []
    for name in names:
        if rounds == 0 or not any(r["config"] == name and r.get("round", 0) > 0 for r in records):
            continue
        before: dict[int, dict] = {}
        for rd in range(rounds + 1):
            now = latest(records, name, rd + 1)
            seed = {i: r["seed"] for i, r in now.items()}
            driven = [r for r in records if r["config"] == name and r.get("round", 0) == rd]
            ok = {i for i, r in now.items() if r["success"]}
            was = {i for i, r in before.items() if r["success"]}
            out.append({"config": name, "round": rd, "episodes": len(driven),
                        "success_rate": round(len(ok) / len(now), 4) if now else None,
                        "failed_seeds": sorted(seed[i] for i in now if i not in ok),
                        "fixed_seeds": sorted(seed[i] for i in ok if i in before and i not in was),
                        "broken_seeds": sorted(seed[i] for i in was if i not in ok),
                        "appended": sum((r.get("reflection") or {}).get("appended", 0) for r in driven)})
            before = now
    return out
