"""Record simulated episodes into the native frame-folder format; parallel, resumable collection; stats.

Episode ``i`` of a collection with base seed ``S`` has its own seed ``episode_seed(S, i)``, scenario
``scenarios[i % len(scenarios)]`` and policy ``policies[(i // len(scenarios)) % len(policies)]`` (so every
scenario gets every policy), so a result never depends on the number of workers, on the cluster tasks
(``num_tasks`` / ``task_index``: task I of N collects only the I-th contiguous range of episodes) or on
resuming. Each episode is written atomically (``EpisodeWriter``: temp folder + rename); a re-run skips
finished episodes and redoes unfinished ones. ``collect_config.yaml`` beside the episodes records the
settings; a re-run with different settings into the same folder is refused rather than mixing two datasets.
``stats.json`` is written by whichever task finds every planned episode finished.

Every policy drives through :class:`~workbench.sim.env.ClosedLoopEnv`, the interface the closed-loop runner
uses: the policy sees exactly the runner's observation frame.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from workbench.config import check, save_config, to_dict
from workbench.errors import ConfigError
from workbench.logs.native import FRAMES_FILE, finished_episode_dirs
from workbench.logs.schema import Camera, Episode, Frame
from workbench.sim import SCENARIOS
from workbench.sim.highway import SimConfig
from workbench.sim.stats import STATS_FILE, collection_stats, format_stats, write_stats  # noqa: F401 (re-exported)
from workbench.sim.workers import WorkerPool, WorkerState, available_cpus  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)

CONFIG_FILE = "collect_config.yaml"
SOURCE = "highway"


@dataclass
class CollectConfig:
    """A collection: ``episodes`` episodes cycling through ``scenarios``, seeds derived from ``seed``."""

    scenarios: list[str] = field(default_factory=lambda: ["highway"])
    episodes: int = 4
    seed: int = 0
    policy: str = "expert"  # expert | teacher | random | mix (= expert,teacher) | a comma list, cycled
    sim: SimConfig = field(default_factory=SimConfig)  # every episode's settings; its scenario comes from scenarios

    def validate(self) -> None:
        bad = [s for s in self.scenarios if s not in SCENARIOS]
        if bad or not self.scenarios:
            raise ConfigError(f"scenario(s) {bad or self.scenarios} not in {SCENARIOS}")
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.sim.scenario != SimConfig.scenario:
            raise ConfigError("sim.scenario is set by scenarios (--scenario), not sim")
        from workbench.sim.policies import policy_cycle

        policy_cycle(self.policy)
        self.sim_config(self.scenarios[0])  # checks the sim fields

    def sim_config(self, scenario: str) -> SimConfig:
        return check(replace(self.sim, scenario=scenario))


@dataclass(frozen=True)
class EpisodeTask:
    index: int
    scenario: str
    seed: int
    episode_id: str
    policy: str = "expert"


def episode_seed(base_seed: int, index: int) -> int:
    """A 31-bit seed for episode ``index``, independent of every other episode's."""
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1)[0] & 0x7FFFFFFF)


def plan(cfg: CollectConfig) -> list[EpisodeTask]:
    from workbench.sim.policies import policy_cycle

    policies = policy_cycle(cfg.policy)
    out = []
    for i in range(cfg.episodes):
        sc = cfg.scenarios[i % len(cfg.scenarios)]
        pol = policies[(i // len(cfg.scenarios)) % len(policies)]
        out.append(EpisodeTask(i, sc, episode_seed(cfg.seed, i), f"{sc}-{cfg.seed}-{i:05d}", pol))
    return out


def task_range(episodes: int, num_tasks: int = 1, task_index: int = 0) -> range:
    """The episodes cluster task ``task_index`` of ``num_tasks`` collects: the task_index-th contiguous range."""
    if num_tasks < 1 or not 0 <= task_index < num_tasks:
        raise ConfigError(f"task index {task_index} is not in [0, num_tasks={num_tasks})")
    return range(task_index * episodes // num_tasks, (task_index + 1) * episodes // num_tasks)


def snapshot_frame(episode_id: str, index: int, timestamp_us: int, snap, image_path: str = "") -> Frame:
    """A schema ``Frame`` from a :class:`~workbench.sim.highway.Snapshot` (no controls / meta-action yet)."""
    from workbench.sim.highway import CAMERA

    h, w = (snap.image.shape[:2] if snap.image.size else (0, 0))
    return Frame(episode_id=episode_id, index=index, timestamp_us=timestamp_us, token=f"{episode_id}/{index}",
                 cameras={CAMERA: Camera(name=CAMERA, image_path=image_path, width=int(w), height=int(h))},
                 ego=snap.ego, command=snap.command, objects=list(snap.objects), crashed=snap.crashed,
                 off_road=snap.off_road, extras=dict(snap.extras))


def label_frame(frame: Frame, step, decision: Any, future_min_speed_mps: float | None = None) -> None:
    """Fill ``controls``, ``meta_action`` and the decision from what happened in the interval
    (``future_min_speed_mps``: the lowest speed within the STOP horizon after the frame, when known)."""
    from workbench.sim import labels

    frame.controls = labels.controls_from(step.mean_steer_rad, step.mean_accel_mps2)
    frame.meta_action = labels.meta_action(step.v_start_mps, step.v_end_mps, step.mean_accel_mps2,
                                           step.lane_change_sides, future_min_speed_mps)
    frame.extras["decision"] = decision if isinstance(decision, str) else {"steer": decision.steer,
                                                                          "acceleration": decision.acceleration}
    frame.extras["steer_rad"] = round(step.mean_steer_rad, 6)
    frame.extras["accel_mps2"] = round(step.mean_accel_mps2, 6)


def record_episode(task: EpisodeTask, sim_cfg, out_dir: str | Path, policy: Any = "expert",
                   *, env=None, sim=None, timings: dict[str, float] | None = None,
                   write_thread: bool = False) -> dict[str, Any]:
    """Simulate one episode and write it atomically to ``out_dir/EPISODE_ID``; returns a small summary.

    ``env`` may be a reusable :class:`~workbench.sim.env.ClosedLoopEnv` of the same config (or ``sim`` a
    :class:`~workbench.sim.highway.HighwaySim`); ``timings`` (seconds) accumulates ``simulate``, ``render``,
    ``observe`` (objects, labels, the policy's decision) and ``write`` for the benchmark. ``policy`` is a
    name (``expert``, ``teacher``, ``random``) or a :class:`~workbench.sim.policies.Policy`.

    A frame is written once the STOP rule's look-ahead (``labels.STOP_HORIZON_S``) is known, so at most
    that many frames wait in memory.

    ``write_thread``: encode and write frames on one background thread (``timings["write"]`` is then only
    the time the loop waits for the writer) instead of inline. cv2 releases the GIL while encoding, but the
    writer's Python parts then contend for the GIL with the simulation: ``workbench bench collect`` measured
    the thread 10-25 points *slower* than inline on the 2-core reference machine even with a core idle, and
    it costs more CPU (so also with every core running a worker). Off by default; the bytes written are the
    same either way.
    """
    from workbench.logs.native import EpisodeWriter
    from workbench.sim.env import ClosedLoopEnv
    from workbench.sim.policies import make_policy

    own_env = env is None
    env = env if env is not None else ClosedLoopEnv(config=sim_cfg, sim=sim)
    policy = make_policy(policy) if isinstance(policy, str) else policy
    t = timings if timings is not None else {}
    for k in ("simulate", "render", "observe", "write"):
        t.setdefault(k, 0.0)
    env.timings = t
    obs = env.reset(task.seed, episode_id=task.episode_id)
    policy.reset(task.seed)
    extras = env.sim.episode_extras()
    extras.update({"episode_index": task.index, "seed": task.seed, "policy": policy.name})
    episode = Episode(episode_id=task.episode_id, source=SOURCE, map_name=task.scenario,
                      frame_rate_hz=float(sim_cfg.policy_hz), extras=extras)
    # One writer thread at most keeps frames in order.
    try:
        with episode_process_state(), EpisodeWriter(out_dir, episode, image_ext=sim_cfg.image_ext) as writer, \
                (ThreadPoolExecutor(1, thread_name_prefix="episode-writer") if write_thread else _InlineExecutor()) as pool:
            counts, end = _drive(env, policy, sim_cfg, writer, pool, t, obs)
            writer.episode.extras["end"] = end
    finally:
        env.timings = None
        if own_env:
            env.close()
    return {"episode_id": task.episode_id, "scenario": task.scenario, "policy": policy.name,
            "frames": writer.num_frames, "end": end, "meta_actions": dict(counts)}


def _drive(env, policy, sim_cfg, writer, pool, t: dict[str, float], obs) -> tuple[Counter, str]:
    """The episode loop: decide, step, label (STOP with look-ahead), write; returns label counts and the end."""
    from workbench.sim import labels

    horizon = max(1, round(labels.STOP_HORIZON_S * sim_cfg.policy_hz))
    waiting: list[tuple[Frame, Any, Any, Any]] = []  # (frame, image, step record, decision), oldest first
    pending: list[Future] = []
    counts: Counter = Counter()

    def flush(final: bool) -> None:
        while waiting and (final or len(waiting) > horizon):
            frame, image, rec, decision = waiting.pop(0)
            future = min([rec.v_end_mps] + [r.v_end_mps for _, _, r, _ in waiting[:horizon - 1]])
            label_frame(frame, rec, decision, future)
            counts[frame.meta_action] += 1
            pending.append(pool.submit(_write_frame, writer, frame, image))
            if len(pending) > 4:  # bound memory; surfaces a write error early
                pending.pop(0).result()

    end = "steps"
    for i in range(sim_cfg.steps):
        t0 = time.perf_counter()
        decision = policy(i, obs.frame)
        reasoning = getattr(policy, "reasoning", None)  # the teacher's R: reflection queues cite it with its S
        if reasoning is not None:
            obs.frame.extras["reasoning"] = reasoning
        t["observe"] += time.perf_counter() - t0
        _, ev = env.step(decision, observe=False)
        t1 = time.perf_counter()
        frame, rec = obs.frame, ev.record
        waiting.append((frame, obs.image, rec, decision))
        flush(False)
        t["write"] += time.perf_counter() - t1
        if frame.crashed or frame.off_road or rec.road_end or rec.deadlock:
            end = ("crashed" if frame.crashed else "off_road" if frame.off_road else
                   "road_end" if rec.road_end else "deadlock")
            break
        if i + 1 < sim_cfg.steps:
            obs = env.observe()
    t1 = time.perf_counter()
    flush(True)
    for f in pending:
        f.result()
    t["write"] += time.perf_counter() - t1
    return counts, end


def _write_frame(writer, frame: Frame, image: np.ndarray) -> None:
    """Add one frame; the writer encodes the RGB image straight into the episode's temp folder (PNG:
    lossless, no row filters)."""
    from workbench.sim.highway import CAMERA

    writer.add_frame(frame, {CAMERA: image})


@contextlib.contextmanager
def episode_process_state() -> Iterator[None]:
    """For one recorded episode: OpenCV on one thread and the cyclic GC paused; both restored on exit (also
    on error), to what they were before.

    OpenCV's thread pool spins after each tiny parallel call (cvtColor), burning the core the simulation or
    another worker needs. The episode's frames are short-lived acyclic objects, and collections triggered by
    them would run inside the simulator's hot loop; one young-generation collection runs when it ends.
    """
    import cv2  # the sim extra; imported with the recorder's other optional dependencies, on use

    threads = cv2.getNumThreads()
    gc_was_enabled = gc.isenabled()
    cv2.setNumThreads(1)
    gc.disable()
    try:
        yield
    finally:
        cv2.setNumThreads(threads)
        if gc_was_enabled:
            gc.enable()
            gc.collect(0)


class _InlineExecutor:
    """``submit`` runs the call at once (the ``write_thread=False`` path of :func:`record_episode`)."""

    def __enter__(self) -> _InlineExecutor:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def submit(self, fn, *args) -> Future:
        fut: Future = Future()
        fut.set_result(fn(*args))
        return fut


def _check_config(out: Path, cfg: CollectConfig) -> None:
    path = out / CONFIG_FILE
    if not path.exists():
        return
    from workbench.config import load_yaml

    old = load_yaml(path)
    new = to_dict(cfg)
    # Growing the number of episodes is a resume too; anything else would mix two datasets.
    old_cmp = {k: v for k, v in old.items() if k != "episodes"}
    new_cmp = {k: v for k, v in new.items() if k != "episodes"}
    if old_cmp != new_cmp:
        diff = sorted(k for k in set(old_cmp) | set(new_cmp) if old_cmp.get(k) != new_cmp.get(k))
        raise ConfigError(f"{path}: {out} was collected with different settings ({', '.join(diff)}); "
                          "use another --out or the same settings to resume")


def collect(cfg: CollectConfig, out_dir: str | Path, *, workers: int = 1, progress: bool = True,
            num_tasks: int = 1, task_index: int = 0, pool: WorkerPool | None = None) -> dict[str, Any]:
    """Collect this task's range of ``cfg.episodes`` episodes into ``out_dir`` (skipping finished ones) and,
    once every planned episode is finished, ``stats.json``; returns a summary.

    ``pool``: warm workers to use (``workers`` is then ignored); otherwise ``workers`` > 1 starts a pool for
    this call and 1 runs in this process."""
    from tqdm import tqdm

    check(cfg)
    mine = task_range(cfg.episodes, num_tasks, task_index)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, cfg)
    save_config(cfg, out / CONFIG_FILE)
    tasks = plan(cfg)
    done = {d.name for d in finished_episode_dirs(out)} if not (out / FRAMES_FILE).exists() else set()
    todo = [t for t in tasks[mine.start:mine.stop] if t.episode_id not in done]
    skipped = len(mine) - len(todo)
    if skipped:
        log.info("resuming: %d of %d episodes already finished in %s", skipped, len(mine), out)
    results = []
    jobs = [(t, cfg.sim_config(t.scenario), str(out), False) for t in todo]  # inline writing (see record_episode)
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), desc="collect", unit="ep", disable=not progress)
    workers = max(1, min(workers, len(todo)))
    with contextlib.ExitStack() as stack:
        if pool is None and workers > 1:
            pool = stack.enter_context(WorkerPool(workers))
        runner = pool.map if pool is not None else _in_process(stack.enter_context(WorkerState()))
        for res in runner(jobs):
            results.append(res)
            bar.update(1)
    bar.close()
    wall = time.perf_counter() - t0
    frames = sum(r["frames"] for r in results)
    finished = {d.name for d in finished_episode_dirs(out)}
    complete = all(t.episode_id in finished for t in tasks)
    if complete:
        write_stats(out)
    return {"out": str(out), "written": len(results), "skipped": skipped, "frames": frames, "seconds": round(wall, 3),
            "frames_per_s": round(frames / wall, 3) if wall > 0 else None, "task": [task_index, num_tasks],
            "episode_range": [mine.start, mine.stop], "complete": complete,
            "episodes": sorted(results, key=lambda r: r["episode_id"])}


def _in_process(state: WorkerState):
    def run(jobs):
        for job in jobs:
            yield state.run(job)
    return run
