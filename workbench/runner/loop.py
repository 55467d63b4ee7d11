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
import time
from pathlib import Path

from workbench.agent.prompts import layout_of
from workbench.config import check, from_dict, load_yaml, save_config, to_dict
from workbench.errors import ConfigError
from workbench.fileio import write_jsonl_atomic
from workbench.runner.agents import Agent, Perception, make_agent
from workbench.runner.bundle import load_bundle
from workbench.runner.config import PRESETS, DriveConfig
from workbench.runner.control import PIDControl
from workbench.runner.durable import DurableLog
from workbench.runner.fast import EndpointLLM, FastSystem, InProcessLLM
from workbench.runner.reflect import FrameQueue, reflect
from workbench.runner.report import write_results
from workbench.runner.rounds import round_key, round_tasks
from workbench.runner.slow import SlowLLM
from workbench.runner.video import EpisodeVideo
from workbench.sim.env import ClosedLoopEnv
from workbench.sim.policies import EXPERT
from workbench.sim.presets import sim_config
from workbench.sim.recorder import episode_seed

log = logging.getLogger(__name__)


def plan(cfg: DriveConfig) -> list[dict]:
    return [{"index": i, "seed": episode_seed(cfg.seed, i), "scenario": cfg.scenarios[i % len(cfg.scenarios)]}
            for i in range(cfg.episodes)]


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


def _step_row(i: int, frame, out, ev, dt_sim: float) -> dict:
    lat = {k: round(v * 1000, 3) for k, v in {**out.latency_s, "simulate": dt_sim}.items()}
    return {"step": i, "frame": frame.token, "t_s": frame.timestamp_us / 1e6, "speed_mps": round(frame.ego.speed, 3),
            "description": out.description, "retrieved": [{"id": a, "similarity": s} for a, s in out.retrieved],
            "decision": out.decision, "reasoning": out.reasoning, "fallback": out.fallback,
            "fallback_detail": out.fallback_detail, "executed_label": ev.meta_action, "latency_ms": lat,
            "collision": ev.collision, "off_road": ev.off_road}


def scene_id(task: dict) -> str:
    return f"drive-{task['scenario']}-{task['seed']}"


def run_episode(env, agent: Agent, task: dict, cfg: DriveConfig, name: str, episode_id: str, bundle=None,
                reflect_on: bool = False, memory_config=None, slow=None) -> tuple[dict, list[dict]]:
    """One episode: (its result row, its step rows)."""
    # Frame ids seed D's sentence variants: they name the seed and scenario only, so every configuration (and
    # every run folder) sees the same wording of the same state; ``episode_id`` stays unique for reflection ids.
    obs = env.reset(task["seed"], episode_id=scene_id(task))
    agent.reset(task["seed"])
    queue = FrameQueue(cfg.queue_m, cfg.queue_hz, env.config.policy_hz)
    bank_size = agent.bank_size
    rows, speeds, fallbacks = [], [], {}
    ev, t_start = None, time.perf_counter()
    video = EpisodeVideo(f"{name} seed {task['seed']}") if cfg.video != "off" else None
    for i in range(cfg.steps):
        t_step = time.perf_counter()
        out = agent.act(obs)
        frame = obs.frame
        if video is not None:
            video.add(obs.image, frame.timestamp_us / 1e6, frame.ego.speed, out.decision, out.fallback,
                      [(a, s, d) for (a, s), d in zip(out.retrieved, out.retrieved_decisions or
                                                      [None] * len(out.retrieved), strict=True)])
        queue.push(frame, obs.image, ev_label(out.decision), out.reasoning, out.description)
        t0 = time.perf_counter()
        obs, ev = env.step(out.decision)
        dt_sim = time.perf_counter() - t0
        rows.append(_step_row(i, frame, out, ev, dt_sim))
        speeds.append(frame.ego.speed)
        if out.fallback:
            fallbacks[out.fallback] = fallbacks.get(out.fallback, 0) + 1
        # The runner's own cost: the step's wall time less the encoder, the LLM and the simulator.
        models_s = dt_sim + sum(out.latency_s.get(k, 0.0) for k in ("embed", "embed_text", "llm"))
        rows[-1]["latency_ms"]["overhead"] = round((time.perf_counter() - t_step - models_s) * 1000, 3)
        if ev.done:
            break
    accident = bool(ev.collision or ev.off_road)
    refl = None
    if accident:
        queue.push(obs.frame, obs.image, "IDLE", None, "")
        if reflect_on and bundle is not None:
            refl = reflect(bundle, queue, episode_id, task["scenario"], memory_config, cfg.queue_m, cfg.queue_hz,
                           {"config": name, "episode_id": episode_id, "seed": task["seed"]}, slow, env=env)
            if refl["appended"]:
                agent.refresh()
    period_s = 1.0 / env.config.policy_hz
    success = not accident and (ev is None or ev.reason in ("max_steps", "road_end", ""))
    video_path = None
    if video is not None and (cfg.video == "all" or not success):
        f = obs.frame  # the state the episode ended in (the collision itself)
        video.add(obs.image, f.timestamp_us / 1e6, f.ego.speed, "END", None, [])
        video.finish(ev.reason if ev else "", bool(ev and ev.collision), refl)
        tag = episode_id.rsplit(".", 1)[-1] if "." in episode_id else episode_id
        written = video.write(Path(cfg.out) / "videos" / name / tag, env.config.policy_hz, cfg.video_format)
        video_path = str(written.relative_to(Path(cfg.out))) if written else None
    steps = len(rows)
    lat_keys = sorted({k for r in rows for k in r["latency_ms"]})
    result = {"key": f"{name}/{task['index']}", "config": name, "index": task["index"], "seed": task["seed"],
              "scenario": task["scenario"], "episode_id": episode_id, "end": ev.reason if ev else "",
              "success": success, "video": video_path,
              "collisions": int(bool(ev and ev.collision)), "off_road": bool(ev and ev.off_road), "steps": steps,
              "distance_m": round(sum(speeds) * period_s, 2),
              "mean_speed_mps": round(sum(speeds) / steps, 3) if steps else 0.0,
              "fallbacks": sum(fallbacks.values()), "fallback_kinds": fallbacks, "bank_size": bank_size,
              "reflection": refl, "wall_s": round(time.perf_counter() - t_start, 3),
              "latency_ms": {k: round(sum(r["latency_ms"].get(k, 0.0) for r in rows) / steps, 3) for k in lat_keys}}
    return result, rows


def ev_label(decision: str) -> str:
    """The S a queued frame carries: the commanded meta-action (the expert's interval is labelled later)."""
    return "IDLE" if decision == EXPERT else decision


def _check_resume(out: Path, cfg: DriveConfig) -> None:
    path = out / "config.yaml"
    if not path.exists():
        return
    # through the dataclass, so a setting added since that run reads as its default, not as a change
    old, new = to_dict(from_dict(DriveConfig, load_yaml(path), str(path))), to_dict(cfg)
    skip = {"episodes", "configs", "plots", "rounds"}  # growing a run is a resume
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
