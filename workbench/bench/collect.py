"""Collection benchmark (``workbench bench collect``): the recorder against the bare simulate+render loop, side by side
in one run.

Method. The same episodes (same seeds) run as (a) the bare loop: render + expert step, nothing recorded;
(b) the recorder writing on a background thread (``record_episode(write_thread=True)``); (c) the recorder
writing inline (what ``collect`` does). Runs are interleaved episode by episode and
each episode keeps its fastest of ``repeats`` runs, so a burst of load from other processes on a shared
machine hits all three alike. Overheads are per frame against (a), in wall-clock and in CPU time (this
process, all threads). The time shares come from (c), where every part runs on the measured thread.
Finally ``collect`` runs ``workers`` spawned workers (wall clock, and per worker inside the workers).
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

MODES = ("bare", "recorder_thread", "recorder_inline")


def _bare_episode(sim, seed: int, steps: int) -> int:
    """Frames of the bare loop for one episode: render + expert advance, nothing recorded."""
    from workbench.sim.highway import EXPERT

    sim.reset(seed)
    frames = 0
    for _ in range(steps):
        sim.render()
        rec = sim.advance(EXPERT)
        frames += 1
        if sim.ego.crashed or not sim.ego.on_road or rec.road_end:
            break
    return frames


def _load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def bench_collect(scenario: str = "highway", *, episodes: int = 3, steps: int = 20, image_size: tuple[int, int] = (640, 360),
                  workers: int = 2, seed: int = 0, repeats: int = 5) -> dict[str, Any]:
    """Frames/s of the bare loop and of the recorder (1 worker, inline and threaded) and of ``collect`` with
    ``workers`` workers, overheads against the bare loop and the recorder's time shares (see the module docstring)."""
    from workbench.config import check
    from workbench.sim.highway import HighwaySim, SimConfig
    from workbench.sim.recorder import CollectConfig, available_cpus, collect, plan, record_episode

    w, h = image_size
    sim_fields = check(SimConfig(steps=steps, image_width=w, image_height=h))
    sim_cfg = replace(sim_fields, scenario=scenario)
    tasks = plan(CollectConfig(scenarios=[scenario], episodes=episodes, seed=seed, sim=sim_fields))
    load_before = _load()
    # best[(episode, mode)] = (wall s, cpu s, frames, timings)
    best: dict[tuple[int, str], tuple[float, float, int, dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        sim = HighwaySim(sim_cfg)
        record_episode(tasks[0], sim_cfg, Path(tmp) / "warm-up", sim=sim)  # viewer, fonts, caches
        run_id = 0
        for _ in range(max(1, repeats)):
            for t in tasks:
                for mode in MODES:
                    run_id += 1
                    timings: dict[str, float] = {}
                    t0, c0 = time.perf_counter(), time.process_time()
                    if mode == "bare":
                        frames = _bare_episode(sim, t.seed, steps)
                    else:
                        frames = record_episode(t, sim_cfg, Path(tmp) / f"run{run_id}", sim=sim, timings=timings,
                                                write_thread=mode == "recorder_thread")["frames"]
                    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                    if wall < best.get((t.index, mode), (float("inf"),))[0]:
                        best[(t.index, mode)] = (wall, cpu, frames, timings)
        par = collect(CollectConfig(scenarios=[scenario], episodes=episodes * workers, seed=seed,
                                    sim=sim_fields), Path(tmp) / "par", workers=workers, progress=False)

    def total(mode: str, i: int) -> float:
        return sum(best[(t.index, mode)][i] for t in tasks)

    frames = {m: sum(best[(t.index, m)][2] for t in tasks) for m in MODES}
    assert len(set(frames.values())) == 1, f"modes ran different episodes: {frames}"
    n = frames["bare"]
    shares: dict[str, float] = {}
    for t in tasks:
        for k, v in best[(t.index, "recorder_inline")][3].items():
            shares[k] = shares.get(k, 0.0) + v
    share_total = sum(shares.values())
    res = {
        "scenario": scenario, "image": f"{w}x{h}", "steps": steps, "frames_per_mode": n,
        "repeats": repeats, "cpus": available_cpus(), "load_avg_1min_before": load_before,
        "bare_loop_frames_per_s": round(n / total("bare", 0), 2),
        # the recorder as collect runs it (inline writing); per frame, against the bare loop, same episodes
        "recorder_frames_per_s_1_worker": round(n / total("recorder_inline", 0), 2),
        "recorder_overhead_vs_bare": round(total("recorder_inline", 0) / total("bare", 0) - 1.0, 4),
        "recorder_cpu_overhead_vs_bare": round(total("recorder_inline", 1) / total("bare", 1) - 1.0, 4),
        # the same with a background writer thread
        "recorder_thread_frames_per_s_1_worker": round(n / total("recorder_thread", 0), 2),
        "recorder_thread_overhead_vs_bare": round(total("recorder_thread", 0) / total("bare", 0) - 1.0, 4),
        "recorder_thread_cpu_overhead_vs_bare": round(total("recorder_thread", 1) / total("bare", 1) - 1.0, 4),
        # wall clock, including spawning the workers and importing highway-env in each (a few seconds)
        f"recorder_frames_per_s_{workers}_workers_wall": par["frames_per_s"],
        # inside the workers: what each worker sustains while they all run
        f"recorder_frames_per_s_per_worker_with_{workers}": round(
            par["frames"] / max(1e-9, sum(e["seconds"] for e in par["episodes"])), 2),
        "time_share": {k: round(v / share_total, 4) for k, v in shares.items()},
        "load_avg_1min_after": _load(),
    }
    return res
