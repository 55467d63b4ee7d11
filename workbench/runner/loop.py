"""``workbench drive``: the closed loop at 2 Hz of simulated time, every configuration on the same seeds.

Per step: D (ground truth through the bank's templates) -> scene token (the bundle's encoder) -> top-k memories
(shared Retriever) -> fast LLM -> meta-action -> control. The meta-action sets a target speed / lane
(``sim.ego.EgoVehicle``: AC/DC move the target speed by 5 m/s, LCL/LCR pick the neighbouring lane, STOP targets
0), tracked every 0.1 s sub-step by ``control``: highway-env's own controllers (default, the controller the
bank's teacher episodes were recorded with, so a decision means in the loop what it meant in the training
data) or the paper's PID controllers (``control=pid``, :mod:`workbench.runner.control`); acceleration is
bounded to [-6, +3] m/s² either way.

The last ``queue_m`` frames at ``queue_hz`` with their D / R / S are kept; on a collision the slow system
(``reflection``: analytic, or an OpenAI-compatible endpoint) reflects on them (:mod:`workbench.runner.reflect`)
for configurations with reflection on.

Outputs in ``RUN/``: ``config.yaml``; ``episodes.jsonl`` (one durable line per finished episode, so a killed
run restarted with the same arguments redoes only unfinished episodes); ``steps/<config>/<episode>.jsonl``
(per-step log); ``results.json``, ``report.md`` and the figures (:mod:`workbench.runner.report`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from workbench.agent.prompts import layout_of
from workbench.config import check, from_dict, load_yaml, save_config, to_dict
from workbench.errors import ConfigError
from workbench.fileio import write_jsonl_atomic
from workbench.runner.agents import Perception, make_agent
from workbench.runner.bundle import load_bundle
from workbench.runner.config import PRESETS, DriveConfig
from workbench.runner.control import PIDControl
from workbench.runner.durable import DurableLog
from workbench.runner.episode import EpisodeRun, run_episode, run_lockstep
from workbench.runner.fast import EndpointLLM, FastSystem, InProcessLLM
from workbench.runner.report import write_results
from workbench.runner.rounds import round_key, round_tasks
from workbench.runner.slow import SlowLLM
from workbench.sim.env import ClosedLoopEnv
from workbench.sim.presets import sim_config
from workbench.sim.recorder import episode_seed

log = logging.getLogger(__name__)


def plan(cfg: DriveConfig) -> list[dict]:
    return [{"index": i, "seed": episode_seed(cfg.seed, i), "scenario": cfg.scenarios[i % len(cfg.scenarios)]}
            for i in range(cfg.first_episode, cfg.first_episode + cfg.episodes)]


def make_fast_system(cfg: DriveConfig, bundle):
    c = cfg.llm
    if c.backend == "endpoint":
        client = EndpointLLM(c.base_url, c.model, c.deadline_s, c.max_new_tokens, c.api_key_env)
    else:
        client = InProcessLLM(bundle.llm_dir, c.max_new_tokens, c.deadline_s, c.threads)
    return FastSystem(client, c.deadline_s, layout=layout_of(bundle.manifest["prompt"]["version"]))


def make_controller(cfg: DriveConfig):
    """The ego's target tracker: None (highway-env's controllers) or a :class:`~workbench.runner.control.PIDControl`."""
    return PIDControl(cfg.pid) if cfg.control == "pid" else None


def make_slow_system(cfg: DriveConfig):
    """The reflection endpoint's client (``reflection=llm``), else None: the analytic slow system."""
    return SlowLLM(cfg.reflection_llm) if cfg.reflection == "llm" else None


def _check_resume(out: Path, cfg: DriveConfig) -> None:
    path = out / "config.yaml"
    if not path.exists():
        return
    # through the dataclass, so a setting added since that run reads as its default, not as a change
    old, new = to_dict(from_dict(DriveConfig, load_yaml(path), str(path))), to_dict(cfg)
    skip = {"episodes", "configs", "plots", "rounds", "batch"}  # growing a run (or batching it) is a resume
    diff = sorted(k for k in set(old) | set(new) if k not in skip and old.get(k) != new.get(k))
    if diff:
        raise ConfigError(f"{path}: {out} holds a drive with different settings ({', '.join(diff)}); use another --out")


def drive(cfg: DriveConfig, progress: bool = True) -> dict:
    """Run every configuration of ``cfg`` (module docstring); returns the results (also in RUN/results.json)."""
    from tqdm import tqdm

    check(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    _check_resume(out, cfg)
    save_config(cfg, out / "config.yaml")
    bundle = load_bundle(cfg.bundle, memory_log=cfg.memory_log, check_hashes=cfg.check_hashes)
    mem_cfg = bundle.memory_config()
    perception = Perception(mem_cfg)
    k = cfg.k if cfg.k is not None else bundle.k
    trained_k = bundle.manifest["retrieval"].get("trained_k")
    if trained_k is not None and k != trained_k:
        log.warning("drive retrieves k=%d memories for an LLM trained at k=%d (recorded in results.json)", k, trained_k)
    tasks = plan(cfg)
    envs: dict[str, ClosedLoopEnv] = {}
    fast = None
    slow = make_slow_system(cfg)
    try:
        with DurableLog(out / "episodes.jsonl", key_field="key", lock=True) as done:
            todo = [(n, t) for n in cfg.configs for t in tasks if f"{n}/{t['index']}" not in done.keys]
            bar = tqdm(total=len(todo), desc="drive", unit="ep", disable=not progress)
            for name in cfg.configs:
                preset = PRESETS[name]
                agent = None
                # round 0 drives every seed; rounds 1..N (reflection-on configurations) re-drive (runner.rounds)
                if cfg.batch > 1 and preset.policy == "fast" and not preset.reflection:
                    # lockstep: cfg.batch episodes side by side, one batched LLM call per step
                    left = [t for t in tasks if round_key(name, t["index"], 0) not in done.keys]
                    if left and fast is None:
                        fast = make_fast_system(cfg, bundle)
                    base = make_agent(preset, perception, bundle, fast, k) if left else None
                    for s in range(0, len(left), cfg.batch):
                        group = left[s:s + cfg.batch]
                        runs = []
                        for slot, task in enumerate(group):
                            sc = task["scenario"]
                            env = envs.get(f"{sc}#{slot}") or envs.setdefault(f"{sc}#{slot}", ClosedLoopEnv(
                                config=sim_config(sc, steps=cfg.steps), controller=make_controller(cfg)))
                            runs.append(EpisodeRun(env, base.fork(), task, cfg, name,
                                                   f"{out.name}.{name}.{task['index']:04d}", bundle))
                        for task, (res, rows) in zip(group, run_lockstep(runs, fast), strict=True):
                            res.update(key=round_key(name, task["index"], 0), round=0)
                            write_jsonl_atomic(out / "steps" / name / f"{task['index']:04d}.jsonl", rows)
                            done.append(res)
                            bar.update(1)
                    continue
                for rd in range(cfg.rounds + 1 if preset.reflection else 1):
                    batch = tasks if rd == 0 else round_tasks(done.records, name, tasks, rd, rd == cfg.rounds)
                    for task in batch:
                        key = round_key(name, task["index"], rd)
                        if key in done.keys:
                            continue
                        if agent is None:
                            if preset.policy == "fast" and fast is None:
                                fast = make_fast_system(cfg, bundle)
                            agent = make_agent(preset, perception, bundle, fast, k)
                        sc = task["scenario"]
                        env = envs.get(sc) or envs.setdefault(sc, ClosedLoopEnv(
                            config=sim_config(sc, steps=cfg.steps), controller=make_controller(cfg)))
                        tag = f"{task['index']:04d}" if rd == 0 else f"r{rd}-{task['index']:04d}"
                        res, rows = run_episode(env, agent, task, cfg, name, f"{out.name}.{name}.{tag}", bundle,
                                                preset.reflection, mem_cfg, slow)
                        res.update(key=key, round=rd)
                        write_jsonl_atomic(out / "steps" / name / f"{tag}.jsonl", rows)
                        done.append(res)  # last: the episode counts as finished once its steps are on disk
                        bar.update(int(rd == 0))
            bar.close()
            records = list(done.records)
    finally:
        for env in envs.values():
            env.close()
        bundle.close()
    return write_results(out, cfg, records, bundle.manifest)
