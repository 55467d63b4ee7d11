"""Record one simulated episode into the native frame-folder format (:func:`record_episode`).

Every policy drives through :class:`~workbench.sim.env.ClosedLoopEnv`, the interface the closed-loop runner
uses: the policy sees exactly the runner's observation frame. :mod:`workbench.sim.recorder` plans and runs a
collection of them, :mod:`workbench.sim.workers` runs them in worker processes.
"""

from __future__ import annotations

import contextlib
import gc
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from workbench.logs.native import EpisodeWriter
from workbench.logs.schema import Episode, Frame
from workbench.sim import labels
from workbench.sim.env import ClosedLoopEnv
from workbench.sim.highway import CAMERA
from workbench.sim.labels import label_frame
from workbench.sim.policies import make_policy

SOURCE = "highway"


@dataclass(frozen=True)
class EpisodeTask:
    index: int
    scenario: str
    seed: int
    episode_id: str
    policy: str = "expert"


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
    writer's Python parts then contend for the GIL with the simulation, so the thread is slower than inline
    even with a core idle (``workbench bench collect`` compares them) and costs more CPU. Off by default; the
    bytes written are the same either way.
    """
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
        if frame.crashed or frame.off_road or rec.end_reason:
            end = "crashed" if frame.crashed else "off_road" if frame.off_road else rec.end_reason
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
