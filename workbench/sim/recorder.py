"""Record simulated episodes into the native frame-folder format; parallel, resumable collection; stats.

Episode ``i`` of a collection with base seed ``S`` has its own seed ``episode_seed(S, i)`` and scenario
``scenarios[i % len(scenarios)]``, so a result never depends on the number of workers or on resuming.
Each episode is written atomically (``EpisodeWriter``: temp folder + rename); a re-run skips finished
episodes and redoes unfinished ones. ``collect_config.yaml`` beside the episodes records the settings; a
re-run with different settings into the same folder is refused rather than mixing two datasets.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import multiprocessing as mp
import time
from collections import Counter
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from workbench.config import from_dict, save_config, to_dict
from workbench.errors import ConfigError
from workbench.fileio import write_json_atomic
from workbench.logs.native import EPISODE_FILE, FRAMES_FILE, finished_episode_dirs
from workbench.logs.schema import META_ACTIONS, Camera, Controls, Episode, Frame
from workbench.sim import SCENARIOS

log = logging.getLogger(__name__)

CONFIG_FILE = "collect_config.yaml"
STATS_FILE = "stats.json"
SOURCE = "highway"


@dataclass
class CollectConfig:
    """A collection: ``episodes`` episodes cycling through ``scenarios``, seeds derived from ``seed``."""

    scenarios: list[str] = field(default_factory=lambda: ["highway"])
    episodes: int = 4
    seed: int = 0
    policy: str = "expert"  # expert | random
    sim: dict[str, Any] = field(default_factory=dict)  # SimConfig fields except scenario (steps, image_width, ...)

    def validate(self) -> None:
        bad = [s for s in self.scenarios if s not in SCENARIOS]
        if bad or not self.scenarios:
            raise ConfigError(f"scenario(s) {bad or self.scenarios} not in {SCENARIOS}")
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if "scenario" in self.sim:
            raise ConfigError("sim.scenario is set by scenarios, not sim")
        if self.policy not in ("expert", "random"):
            raise ConfigError(f"policy {self.policy!r} is not one of ['expert', 'random']")
        self.sim_config(self.scenarios[0])  # checks the sim fields

    def sim_config(self, scenario: str):
        from workbench.sim.highway import SimConfig

        return from_dict(SimConfig, {**self.sim, "scenario": scenario}, "sim")


@dataclass(frozen=True)
class EpisodeTask:
    index: int
    scenario: str
    seed: int
    episode_id: str


def episode_seed(base_seed: int, index: int) -> int:
    """A 31-bit seed for episode ``index``, independent of every other episode's."""
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1)[0] & 0x7FFFFFFF)


def plan(cfg: CollectConfig) -> list[EpisodeTask]:
    out = []
    for i in range(cfg.episodes):
        sc = cfg.scenarios[i % len(cfg.scenarios)]
        s = episode_seed(cfg.seed, i)
        out.append(EpisodeTask(i, sc, s, f"{sc}-{cfg.seed}-{i:05d}"))
    return out


def snapshot_frame(episode_id: str, index: int, timestamp_us: int, snap, image_path: str = "") -> Frame:
    """A schema ``Frame`` from a :class:`~workbench.sim.highway.Snapshot` (no controls / meta-action yet)."""
    from workbench.sim.highway import CAMERA

    h, w = (snap.image.shape[:2] if snap.image.size else (0, 0))
    return Frame(episode_id=episode_id, index=index, timestamp_us=timestamp_us, token=f"{episode_id}/{index}",
                 cameras={CAMERA: Camera(name=CAMERA, image_path=image_path, width=int(w), height=int(h))},
                 ego=snap.ego, command=snap.command, objects=list(snap.objects), crashed=snap.crashed,
                 off_road=snap.off_road, extras=dict(snap.extras))


def label_frame(frame: Frame, step, decision: Any) -> None:
    """Fill ``controls``, ``meta_action``, the interval command and the decision from what happened in the interval."""
    from workbench.sim import labels

    frame.controls = labels.controls_from(step.mean_steer_rad, step.mean_accel_mps2)
    frame.meta_action = labels.meta_action(step.v_start_mps, step.v_end_mps, step.mean_accel_mps2, step.lane_change_sides)
    frame.command = labels.interval_command(frame.command, step.lane_change_sides)
    frame.extras["decision"] = decision if isinstance(decision, str) else {"steer": decision.steer,
                                                                          "acceleration": decision.acceleration}
    frame.extras["steer_rad"] = round(step.mean_steer_rad, 6)
    frame.extras["accel_mps2"] = round(step.mean_accel_mps2, 6)


def record_episode(task: EpisodeTask, sim_cfg, out_dir: str | Path, policy: Any = "expert",
                   *, sim=None, timings: dict[str, float] | None = None, write_thread: bool = False) -> dict[str, Any]:
    """Simulate one episode and write it atomically to ``out_dir/EPISODE_ID``; returns a small summary.

    ``sim`` may be a reusable :class:`HighwaySim` of the same config; ``timings`` (seconds) accumulates
    ``simulate``, ``render``, ``observe`` (objects, labels) and ``write`` for the benchmark. ``policy`` is a
    name (``expert``, ``random``) or a :class:`~workbench.sim.policies.Policy`.

    ``write_thread``: encode and write frames on one background thread (``timings["write"]`` is then only
    the time the loop waits for the writer) instead of inline. cv2 releases the GIL while encoding, but the
    writer's Python parts then contend for the GIL with the simulation: ``workbench bench collect`` measured
    the thread 10-25 points *slower* than inline on the 2-core reference machine even with a core idle, and
    it costs more CPU (so also with every core running a worker). Off by default; the bytes written are the
    same either way.
    """
    from workbench.logs.native import EpisodeWriter
    from workbench.sim.highway import HighwaySim
    from workbench.sim.policies import make_policy

    sim = sim or HighwaySim(sim_cfg)
    policy = make_policy(policy) if isinstance(policy, str) else policy
    policy_name = policy.name
    sim.reset(task.seed)
    policy.reset(task.seed)
    t = timings if timings is not None else {}
    for k in ("simulate", "render", "observe", "write"):
        t.setdefault(k, 0.0)
    extras = sim.episode_extras()
    extras.update({"episode_index": task.index, "seed": task.seed, "policy": policy_name})
    episode = Episode(episode_id=task.episode_id, source=SOURCE, map_name=task.scenario,
                      frame_rate_hz=float(sim_cfg.policy_hz), extras=extras)
    period_us = 1_000_000 // sim_cfg.policy_hz
    counts: Counter = Counter()
    end = "steps"
    # One writer thread at most keeps frames in order. OpenCV runs single-threaded meanwhile: its thread pool
    # spins after each tiny parallel call (cvtColor), burning the core the simulation or another worker needs.
    import cv2

    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    pending: list[Future] = []
    with _restore_cv_threads(cv_threads), EpisodeWriter(out_dir, episode, image_ext=sim_cfg.image_ext) as writer, \
            (ThreadPoolExecutor(1, thread_name_prefix="episode-writer") if write_thread else _InlineExecutor()) as pool:
        for i in range(sim_cfg.steps):
            t0 = time.perf_counter()
            image = sim.render()
            t1 = time.perf_counter()
            snap = sim.observe(image=False)
            snap.image = image
            frame = snapshot_frame(task.episode_id, i, i * period_us, snap)
            decision = policy(i, snap)
            t2 = time.perf_counter()
            step = sim.advance(decision)
            t3 = time.perf_counter()
            label_frame(frame, step, decision)
            pending.append(pool.submit(_write_frame, writer, frame, image))
            if len(pending) > 4:  # bound memory; surfaces a write error early
                pending.pop(0).result()
            t4 = time.perf_counter()
            t["render"] += t1 - t0
            t["observe"] += t2 - t1
            t["simulate"] += t3 - t2
            t["write"] += t4 - t3
            counts[frame.meta_action] += 1
            if frame.crashed or frame.off_road or step.road_end:
                end = "crashed" if frame.crashed else ("off_road" if frame.off_road else "road_end")
                break
        t4 = time.perf_counter()
        for f in pending:
            f.result()
        t["write"] += time.perf_counter() - t4
        writer.episode.extras["end"] = end
    return {"episode_id": task.episode_id, "scenario": task.scenario, "frames": writer.num_frames, "end": end,
            "meta_actions": dict(counts)}


def _write_frame(writer, frame: Frame, image: np.ndarray) -> None:
    """Add one frame; the writer encodes the RGB image straight into the episode's temp folder (PNG:
    lossless, no row filters)."""
    from workbench.sim.highway import CAMERA

    writer.add_frame(frame, {CAMERA: image})


@contextlib.contextmanager
def _restore_cv_threads(n: int):
    # The cyclic GC is paused for the episode: its frames are short-lived acyclic objects, and collections
    # triggered by them would run inside the simulator's hot loop. It runs once when the episode ends.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        import cv2

        cv2.setNumThreads(n)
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


_WORKER_SIMS: dict[str, Any] = {}


def _init_worker() -> None:
    import faulthandler
    import os
    import sys

    if os.environ.get("WORKBENCH_DEBUG_WORKERS"):
        faulthandler.dump_traceback_later(20, file=sys.stderr)
    _exit_with_parent(os.getppid())


def _exit_with_parent(parent: int) -> None:
    """A worker whose collection was killed (SIGKILL, OOM) exits too, instead of finishing its episode
    as an orphan that would race a resumed run over the same temp folder."""
    import os
    import signal
    import threading

    try:  # Linux: the kernel signals us when the parent dies
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:  # elsewhere (and a race-free backstop): poll the parent id
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker(args: tuple) -> dict[str, Any]:
    task, sim_fields, out_dir, policy, write_thread = args
    from workbench.sim.highway import HighwaySim, SimConfig

    cfg = from_dict(SimConfig, {**sim_fields, "scenario": task.scenario}, "sim")
    key = repr(cfg)  # one simulator per distinct config, reused across episodes (reset re-seeds everything)
    if key not in _WORKER_SIMS:
        _WORKER_SIMS[key] = sim = HighwaySim(cfg)
        sim.reset(task.seed)  # creates the viewer (pygame, fonts) outside the timed episode; reset re-seeds
        sim.render()
    t0 = time.perf_counter()
    out = record_episode(task, cfg, out_dir, policy, sim=_WORKER_SIMS[key], write_thread=write_thread)
    out["seconds"] = time.perf_counter() - t0
    return out


def available_cpus() -> int:
    """Cores this process may run on."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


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


def collect(cfg: CollectConfig, out_dir: str | Path, *, workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Collect ``cfg.episodes`` episodes into ``out_dir`` (skipping finished ones); returns a summary."""
    from tqdm import tqdm

    cfg.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, cfg)
    save_config(cfg, out / CONFIG_FILE)
    tasks = plan(cfg)
    done = {d.name for d in finished_episode_dirs(out)} if not (out / FRAMES_FILE).exists() else set()
    todo = [t for t in tasks if t.episode_id not in done]
    skipped = len(tasks) - len(todo)
    if skipped:
        log.info("resuming: %d of %d episodes already finished in %s", skipped, len(tasks), out)
    results = []
    workers = max(1, min(workers, len(todo)))
    args = [(t, cfg.sim, str(out), cfg.policy, False) for t in todo]  # inline writing (see record_episode)
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), desc="collect", unit="ep", disable=not progress)
    if workers == 1:
        for a in args:
            results.append(_worker(a))
            bar.update(1)
    else:
        # spawn: pygame/SDL state does not survive fork reliably. A worker that dies raises BrokenProcessPool
        # (finished episodes stay; a re-run resumes) instead of hanging like multiprocessing.Pool would.
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                 initializer=_init_worker) as pool:
            for fut in as_completed([pool.submit(_worker, a) for a in args]):
                results.append(fut.result())
                bar.update(1)
    bar.close()
    wall = time.perf_counter() - t0
    frames = sum(r["frames"] for r in results)
    return {"out": str(out), "written": len(results), "skipped": skipped, "frames": frames, "seconds": round(wall, 3),
            "frames_per_s": round(frames / wall, 3) if wall > 0 else None, "episodes": sorted(results, key=lambda r: r["episode_id"])}


STEER_BINS = (-1.0, -0.1, -0.02, -0.005, 0.005, 0.02, 0.1, 1.0)
BRAKE_BINS = (0.0, 1e-6, 0.1, 0.3, 0.6, 1.0)


def _hist(values: list[float], edges: tuple[float, ...]) -> dict[str, int]:
    counts, _ = np.histogram(np.clip(values, edges[0], edges[-1]), bins=np.array(edges))
    return {f"[{edges[i]:g},{edges[i + 1]:g})": int(c) for i, c in enumerate(counts)}


def collection_stats(out_dir: str | Path) -> dict[str, Any]:
    """Steer / brake / meta-action / command histograms per scenario over the finished episodes in ``out_dir``."""
    per: dict[str, dict[str, Any]] = {}
    for d in finished_episode_dirs(out_dir):
        meta = json.loads((d / EPISODE_FILE).read_text())
        sc = meta.get("map_name", "?")
        s = per.setdefault(sc, {"episodes": 0, "frames": 0, "crashed": 0, "steer": [], "brake": [],
                                "meta_action": Counter(), "command": Counter()})
        s["episodes"] += 1
        with open(d / FRAMES_FILE) as fh:
            for line in fh:
                f = json.loads(line)
                s["frames"] += 1
                c = f.get("controls") or Controls().to_dict()
                s["steer"].append(c["steer"])
                s["brake"].append(c["brake"])
                s["meta_action"][f.get("meta_action")] += 1
                s["command"][f.get("command")] += 1
                s["crashed"] += bool(f.get("crashed"))
    out = {}
    for sc, s in sorted(per.items()):
        out[sc] = {"episodes": s["episodes"], "frames": s["frames"], "crashed_frames": s["crashed"],
                   "steer": _hist(s["steer"], STEER_BINS), "brake": _hist(s["brake"], BRAKE_BINS),
                   "meta_action": {a: s["meta_action"].get(a, 0) for a in META_ACTIONS},
                   "command": dict(sorted(s["command"].items(), key=lambda kv: str(kv[0])))}
    return out


def format_stats(stats: dict[str, Any]) -> str:
    lines = []
    for sc, s in stats.items():
        lines.append(f"{sc}: {s['episodes']} episodes, {s['frames']} frames, {s['crashed_frames']} crashed frames")
        for key in ("meta_action", "steer", "brake", "command"):
            lines.append(f"  {key:<11} " + "  ".join(f"{k}:{v}" for k, v in s[key].items()))
    return "\n".join(lines)


def write_stats(out_dir: str | Path) -> dict[str, Any]:
    stats = collection_stats(out_dir)
    write_json_atomic(Path(out_dir) / STATS_FILE, stats)
    return stats
