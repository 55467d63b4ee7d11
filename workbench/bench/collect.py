"""Collection benchmark (``workbench bench collect``): the recorder against the bare simulate+render loop, side by side
in one run.

Method. The same episodes (same seeds) run as (a) the bare loop: render + expert step, nothing recorded;
(b) the recorder writing on a background thread (``record_episode(write_thread=True)``); (c) the recorder
writing inline (what ``collect`` does). Runs are interleaved episode by episode and
each episode keeps its fastest of ``repeats`` runs, so a burst of load from other processes on a shared
machine hits all three alike. Overheads are per frame against (a), in wall-clock and in CPU time (this
process, all threads). The time shares come from (c), where every part runs on the measured thread.
Finally ``collect`` runs ``parallel_episodes`` episodes with 1 and with ``workers`` warm workers
(``WorkerPool``: started and their simulators built before the clock starts; alternated, best of
``parallel_repeats``), the speed-up of N over 1, and once cold (spawning the workers inside the clock).
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from workbench.config import check
from workbench.sim.episode import record_episode
from workbench.sim.highway import EXPERT, HighwaySim, SimConfig
from workbench.sim.recorder import CollectConfig, collect, plan
from workbench.sim.workers import WorkerPool, available_cpus

MODES = ("bare", "recorder_thread", "recorder_inline")


def _bare_episode(sim, seed: int, steps: int) -> int:
    """Frames of the bare loop for one episode: render + expert advance, nothing recorded."""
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


def _warm_collects(par_cfg, tmp: Path, workers: int, repeats: int, pool_cls, collect) -> dict[int, dict[str, Any]]:
    """``collect`` summaries keyed by pool size (1 and ``workers``), the fastest of ``repeats`` alternated runs
    on pools whose workers started and built their simulators before the clock."""
    warm: dict[int, dict[str, Any]] = {}
    sim_cfgs = [par_cfg.sim_config(sc) for sc in par_cfg.scenarios]
    with pool_cls(1) as one, pool_cls(workers) as many:
        for pool in (one, many):
            pool.warm(sim_cfgs)
        for r in range(max(1, repeats)):
            for name, pool in (("one", one), ("many", many)):
                got = collect(par_cfg, tmp / f"warm-{name}-{r}", pool=pool, progress=False)
                if pool.size not in warm or got["seconds"] < warm[pool.size]["seconds"]:
                    warm[pool.size] = got
    return warm


def bench_collect(scenario: str = "highway", *, episodes: int = 3, steps: int = 20,
                  image_size: tuple[int, int] | None = None, workers: int = 2, seed: int = 0, repeats: int = 5,
                  parallel_episodes: int = 16, parallel_repeats: int = 2) -> dict[str, Any]:
    """Frames/s of the bare loop and of the recorder (1 worker, inline and threaded), of ``collect`` with 1 and
    ``workers`` warm workers (and the speed-up) and cold, overheads against the bare loop and the recorder's
    time shares (see the module docstring). ``image_size`` (width, height): None is the simulator's default."""
    size = {} if image_size is None else {"image_width": image_size[0], "image_height": image_size[1]}
    sim_fields = check(SimConfig(steps=steps, **size))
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
        par_cfg = CollectConfig(scenarios=[scenario], episodes=parallel_episodes, seed=seed, sim=sim_fields)
        par = collect(par_cfg, Path(tmp) / "cold", workers=workers, progress=False)  # spawn inside the clock
        warm = _warm_collects(par_cfg, Path(tmp), workers, parallel_repeats, WorkerPool, collect)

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
        "scenario": scenario, "image": f"{sim.view.width}x{sim.view.height}", "steps": steps, "frames_per_mode": n,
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
        # collect with warm workers, same episodes: 1 vs N, and the speed-up
        "parallel_episodes": parallel_episodes, "parallel_frames": warm[1]["frames"],
        "collect_frames_per_s_1_worker_warm": warm[1]["frames_per_s"],
        f"collect_frames_per_s_{workers}_workers_warm": warm[workers]["frames_per_s"],
        f"speedup_{workers}_workers_vs_1": round(warm[workers]["frames_per_s"] / warm[1]["frames_per_s"], 3),
        # CPU per frame inside the workers: equal for 1 and N means the pool adds no work, so on N idle cores
        # the speed-up is N x their ratio (the wall-clock figure above needs N cores free of other load)
        "collect_worker_cpu_ms_per_frame": {str(k): round(1e3 * sum(e["cpu_seconds"] for e in r["episodes"])
                                                          / max(1, r["frames"]), 3) for k, r in sorted(warm.items())},
        # wall clock, including spawning the workers and importing highway-env in each (about a second)
        f"recorder_frames_per_s_{workers}_workers_wall": par["frames_per_s"],
        # inside the workers: what each worker sustains while they all run
        f"recorder_frames_per_s_per_worker_with_{workers}": round(
            par["frames"] / max(1e-9, sum(e["seconds"] for e in par["episodes"])), 2),
        "time_share": {k: round(v / share_total, 4) for k, v in shares.items()},
        "load_avg_1min_after": _load(),
    }
    return res
