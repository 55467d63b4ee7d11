"""``workbench bench collect``: recorder throughput against the bare simulate+render loop, side by side in one run.

Method. The same episodes (same seeds) run as (a) the bare loop: render + expert step, nothing recorded;
(b) the recorder writing on a background thread (``record_episode(write_thread=True)``); (c) the recorder
writing inline (what ``collect`` does). Runs are interleaved episode by episode and
each episode keeps its fastest of ``--repeats`` runs, so a burst of load from other processes on a shared
machine hits all three alike. Overheads are per frame against (a), in wall-clock and in CPU time (this
process, all threads). The time shares come from (c), where every part runs on the measured thread.
Finally ``collect`` runs ``--parallel-episodes`` episodes with 1 and with ``--workers`` warm workers
(``WorkerPool``: started and their simulators built before the clock starts; alternated, best of
``--parallel-repeats``), the speed-up of N over 1, and once cold (spawning the workers inside the clock).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

HELP = "benchmark collection: bare loop vs recorder side by side, frames/s per worker and with N workers, time shares"

MODES = ("bare", "recorder_thread", "recorder_inline")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="highway", help="scenario (default highway)")
    p.add_argument("--episodes", type=int, default=3, help="episodes per measurement (default 3)")
    p.add_argument("--steps", type=int, default=20, help="decision steps per episode (default 20)")
    p.add_argument("--image-size", default=None, help="WIDTHxHEIGHT (default: the simulator's, 160x352 ego view)")
    p.add_argument("--workers", type=int, default=2, help="workers for the parallel measurement (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="runs per episode and mode, keep the fastest (default 5)")
    p.add_argument("--parallel-episodes", type=int, default=16,
                   help="episodes of the 1-worker vs N-worker collection (default 16)")
    p.add_argument("--parallel-repeats", type=int, default=2, help="alternated runs of each, keep the best (default 2)")
    p.add_argument("--out", default="bench/collect.json", help="JSON output path")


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


def run(args: argparse.Namespace) -> int:
    from workbench.config import from_dict
    from workbench.sim.highway import HighwaySim, SimConfig
    from workbench.sim.recorder import (
        CollectConfig,
        WorkerPool,
        available_cpus,
        collect,
        plan,
        record_episode,
    )

    fields: dict = {"steps": args.steps}
    if args.image_size:
        w, h = (int(v) for v in args.image_size.lower().split("x"))
        fields.update(image_width=w, image_height=h)
    sim_cfg = from_dict(SimConfig, {**fields, "scenario": args.scenario}, "sim")
    w, h = sim_cfg.image_width, sim_cfg.image_height
    tasks = plan(CollectConfig(scenarios=[args.scenario], episodes=args.episodes, seed=args.seed, sim=fields))
    load_before = _load()
    # best[(episode, mode)] = (wall s, cpu s, frames, timings)
    best: dict[tuple[int, str], tuple[float, float, int, dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        sim = HighwaySim(sim_cfg)
        record_episode(tasks[0], sim_cfg, Path(tmp) / "warm-up", sim=sim)  # viewer, fonts, caches
        run_id = 0
        for _ in range(max(1, args.repeats)):
            for t in tasks:
                for mode in MODES:
                    run_id += 1
                    timings: dict[str, float] = {}
                    t0, c0 = time.perf_counter(), time.process_time()
                    if mode == "bare":
                        frames = _bare_episode(sim, t.seed, args.steps)
                    else:
                        frames = record_episode(t, sim_cfg, Path(tmp) / f"run{run_id}", sim=sim, timings=timings,
                                                write_thread=mode == "recorder_thread")["frames"]
                    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                    if wall < best.get((t.index, mode), (float("inf"),))[0]:
                        best[(t.index, mode)] = (wall, cpu, frames, timings)
        par_cfg = CollectConfig(scenarios=[args.scenario], episodes=args.parallel_episodes, seed=args.seed, sim=fields)
        par = collect(par_cfg, Path(tmp) / "cold", workers=args.workers, progress=False)  # spawn inside the clock
        warm: dict[int, dict] = {}
        with WorkerPool(1) as one, WorkerPool(args.workers) as many:
            for pool in (one, many):
                pool.warm(fields, [args.scenario])
            for r in range(max(1, args.parallel_repeats)):
                for name, pool in (("one", one), ("many", many)):
                    got = collect(par_cfg, Path(tmp) / f"warm-{name}-{r}", pool=pool, progress=False)
                    if pool.size not in warm or got["seconds"] < warm[pool.size]["seconds"]:
                        warm[pool.size] = got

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
        "scenario": args.scenario, "image": f"{w}x{h}", "steps": args.steps, "frames_per_mode": n,
        "repeats": args.repeats, "cpus": available_cpus(), "load_avg_1min_before": load_before,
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
        "parallel_episodes": args.parallel_episodes, "parallel_frames": warm[1]["frames"],
        "collect_frames_per_s_1_worker_warm": warm[1]["frames_per_s"],
        f"collect_frames_per_s_{args.workers}_workers_warm": warm[args.workers]["frames_per_s"],
        f"speedup_{args.workers}_workers_vs_1": round(warm[args.workers]["frames_per_s"] / warm[1]["frames_per_s"], 3),
        # CPU per frame inside the workers: equal for 1 and N means the pool adds no work, so on N idle cores
        # the speed-up is N x their ratio (the wall-clock figure above needs N cores free of other load)
        "collect_worker_cpu_ms_per_frame": {str(n): round(1e3 * sum(e["cpu_seconds"] for e in r["episodes"])
                                                          / max(1, r["frames"]), 3) for n, r in sorted(warm.items())},
        # wall clock, including spawning the workers and importing highway-env in each (about a second)
        f"recorder_frames_per_s_{args.workers}_workers_wall": par["frames_per_s"],
        # inside the workers: what each worker sustains while they all run
        f"recorder_frames_per_s_per_worker_with_{args.workers}": round(
            par["frames"] / max(1e-9, sum(e["seconds"] for e in par["episodes"])), 2),
        "time_share": {k: round(v / share_total, 4) for k, v in shares.items()},
        "load_avg_1min_after": _load(),
    }
    from workbench.fileio import write_json_atomic

    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(args.out, res)}")
    return 0
