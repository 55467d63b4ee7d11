"""``workbench bench drive``: the closed loop's cost per step, by stage, and the runner's own overhead;
``--lockstep N``: decisions per second of N episodes one by one against side by side (:func:`bench_lockstep`).

The runner's overhead per step (``latency_ms.overhead`` of every step row) is the step's wall time less the model
calls (scene encoder, fast LLM) and the simulator (physics + render): D rendering, retrieval, prompt building,
queue, step logging. Goal: <= 5 ms. Episode resets are outside the steps (``episode_wall_ms_per_step`` has them). Each
configuration drives the same seeds; the fast configuration runs the bundle's real encoder and LLM, the
teacher configuration the rule table (no model at all), side by side in one run.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from workbench.config import check, from_dict
from workbench.runner.agents import Perception, make_agent
from workbench.runner.bundle import load_bundle
from workbench.runner.config import PRESETS, DriveConfig
from workbench.runner.episode import EpisodeRun, run_episode, run_lockstep
from workbench.runner.loop import make_fast_system, plan
from workbench.sim.env import ClosedLoopEnv
from workbench.sim.highway import SimConfig

MODEL_STAGES = ("embed", "embed_text", "llm", "simulate")
GOAL_OVERHEAD_MS = 5.0


def _load(bundle: str, scratch: str):
    """The bundle with its memory log in ``scratch``: a benchmark writes nothing into the bundle it measures (a
    shipped one included), not even the log's lock."""
    return load_bundle(bundle, memory_log=Path(scratch) / "appended.jsonl")


def bench_lockstep(bundle: str, *, episodes: int = 16, steps: int = 10, seed: int = 0, config: str = "fast_tokens",
                   llm_overrides: dict | None = None) -> dict:
    """Decisions per second of ``config`` driving ``episodes`` one by one against all of them side by side in
    lockstep (one batched LLM call per step), on the same seeds in one run, and whether every decision agrees."""
    cfg = check(from_dict(DriveConfig, {"bundle": bundle, "out": "bench", "episodes": episodes, "steps": steps,
                                        "seed": seed, "configs": [config], "llm": llm_overrides or {}}))
    scratch = tempfile.TemporaryDirectory(prefix="bench-drive-")
    b = _load(bundle, scratch.name)
    perception = Perception(b.memory_config())
    fast = make_fast_system(cfg, b)
    agent = make_agent(PRESETS[config], perception, b, fast, b.k)
    tasks = plan(cfg)
    envs = [ClosedLoopEnv(config=SimConfig(steps=steps)) for _ in tasks]
    try:
        t0 = time.perf_counter()
        one = [run_episode(envs[0], agent, t, cfg, config, f"bench.one.{t['index']}")[1] for t in tasks]
        one_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        runs = [EpisodeRun(env, agent.fork(), t, cfg, config, f"bench.lockstep.{t['index']}")
                for env, t in zip(envs, tasks, strict=True)]
        many = [rows for _, rows in run_lockstep(runs, fast)]
        many_s = time.perf_counter() - t0
    finally:
        for env in envs:
            env.close()
        b.close()
        scratch.cleanup()
    n_one, n_many = sum(map(len, one)), sum(map(len, many))
    same = [a["decision"] == c["decision"] for ra, rc in zip(one, many, strict=True) for a, c in zip(ra, rc)]
    return {"config": config, "episodes": episodes, "steps_max": steps,
            "one_by_one": {"decisions": n_one, "seconds": round(one_s, 3), "decisions_per_s": round(n_one / one_s, 3)},
            "lockstep": {"decisions": n_many, "seconds": round(many_s, 3),
                         "decisions_per_s": round(n_many / many_s, 3)},
            "speedup": round((n_many / many_s) / (n_one / one_s), 3),
            "same_decisions": sum(same), "compared_decisions": len(same),
            "same_episode_lengths": [len(r) for r in one] == [len(r) for r in many], "goal_speedup": 4.0}


def bench_drive(bundle: str, *, configs: tuple[str, ...] = ("teacher", "fast_tokens"), episodes: int = 2,
                steps: int = 10, seed: int = 0, llm_overrides: dict | None = None) -> dict:
    cfg = check(from_dict(DriveConfig, {"bundle": bundle, "out": "bench", "episodes": episodes, "steps": steps,
                                        "seed": seed, "configs": list(configs), "llm": llm_overrides or {}}))
    out: dict = {"bundle": str(Path(bundle)), "episodes": episodes, "steps_max": steps, "goal_overhead_ms": GOAL_OVERHEAD_MS,
                 "configs": {}}
    with tempfile.TemporaryDirectory(prefix="bench-drive-") as scratch:
        t0 = time.perf_counter()
        b = _load(bundle, scratch)
        out["bundle_load_s"] = round(time.perf_counter() - t0, 3)
        try:
            perception = Perception(b.memory_config())
            fast = make_fast_system(cfg, b) if any(PRESETS[c].policy == "fast" for c in configs) else None
            with ClosedLoopEnv(config=SimConfig(steps=steps)) as env:
                for name in configs:
                    agent = make_agent(PRESETS[name], perception, b, fast, b.k)
                    rows, wall = [], 0.0
                    for task in plan(cfg):
                        t1 = time.perf_counter()
                        _, ep_rows = run_episode(env, agent, task, cfg, name, f"bench.{name}.{task['index']}")
                        wall += time.perf_counter() - t1
                        rows += ep_rows
                    out["configs"][name] = _summary(rows, wall)
        finally:
            b.close()
    fast_cfg = next((c for c in out["configs"].values() if "llm" in c["stages_ms"]), None)
    ref = out["configs"].get("teacher")
    if fast_cfg and ref:
        out["overhead_ratio_fast_vs_teacher"] = round(fast_cfg["overhead_ms_per_step"] /
                                                      max(ref["overhead_ms_per_step"], 1e-9), 3)
    out["meets_goal"] = all(c["overhead_ms_per_step"] <= GOAL_OVERHEAD_MS for c in out["configs"].values())
    return out


def _summary(rows: list[dict], wall_s: float) -> dict:
    n = max(len(rows), 1)
    stages = sorted({k for r in rows for k in r["latency_ms"]})
    st = {}
    for s in stages:
        v = np.asarray([r["latency_ms"].get(s, 0.0) for r in rows])
        st[s] = {"mean": round(float(v.mean()), 3), "p95": round(float(np.percentile(v, 95)), 3)}
    models = sum(st[s]["mean"] for s in MODEL_STAGES if s in st)
    return {"steps": len(rows), "episode_wall_ms_per_step": round(wall_s * 1000 / n, 3), "stages_ms": st,
            "model_and_sim_ms_per_step": round(models, 3), "overhead_ms_per_step": st["overhead"]["mean"],
            "overhead_ms_p95": st["overhead"]["p95"]}
