"""Who runs the episodes of a collection: :class:`WorkerState` (one process's simulators) and :class:`WorkerPool`
(spawned processes that stay warm and take episodes one at a time).

State is explicit: a :class:`WorkerState` is created for one collection in this process (``workers=1``) or
once per worker process by its main loop, and closed with it; nothing is cached at module level, so one
collection never sees another's simulators.

The pool hands out episodes dynamically (the next episode goes to whichever worker is idle), so a slow
episode does not hold the others up. Workers start once (importing highway-env and building a simulator
costs about a second each) and can run several collections (``collect(..., pool=pool)``); ``warm()``
builds each worker's simulators before the first episode. A worker that dies (SIGKILL, OOM) fails the
collection with a clear error instead of hanging; workers exit with the parent.
"""

from __future__ import annotations

import ctypes
import faulthandler
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections.abc import Iterable, Iterator
from multiprocessing.connection import wait
from typing import Any

from workbench.errors import WorkbenchError
from workbench.sim.env import ClosedLoopEnv
from workbench.sim.episode import record_episode


class WorkerState:
    """The closed-loop environments (one per distinct simulator config) and policies one worker reuses across
    episodes (``reset`` re-seeds everything)."""

    def __init__(self) -> None:
        self._envs: dict[str, Any] = {}

    def env(self, sim_cfg: Any) -> Any:
        key = repr(sim_cfg)
        if key not in self._envs:
            env = ClosedLoopEnv(config=sim_cfg)
            env.reset(0)  # creates the viewer (pygame, fonts) outside the first timed episode
            self._envs[key] = env
        return self._envs[key]

    def run(self, job: tuple) -> dict[str, Any]:
        """Record one episode: ``job = (task, sim_cfg, out_dir, write_thread)``, ``sim_cfg`` the task's checked
        :class:`~workbench.sim.highway.SimConfig` (``CollectConfig.sim_config(task.scenario)``)."""
        task, cfg, out_dir, write_thread = job
        t0, c0 = time.perf_counter(), time.process_time()
        out = record_episode(task, cfg, out_dir, task.policy, env=self.env(cfg), write_thread=write_thread)
        out["seconds"] = time.perf_counter() - t0
        out["cpu_seconds"] = time.process_time() - c0  # this process; the load-independent cost of the episode
        return out

    def warm(self, sim_cfgs: Iterable[Any]) -> None:
        """Build the environments of ``sim_cfgs`` (SimConfigs, one per scenario) now."""
        for cfg in sim_cfgs:
            self.env(cfg)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def __enter__(self) -> WorkerState:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _worker_main(conn: Any, parent: int) -> None:
    """A worker process: answer ``("warm", sim_cfgs)`` and ``("run", job)`` messages until None."""
    if os.environ.get("WORKBENCH_DEBUG_WORKERS"):
        faulthandler.dump_traceback_later(20, file=sys.stderr)
    _exit_with_parent(parent)
    with WorkerState() as state:
        while True:
            msg = conn.recv()
            if msg is None:
                return
            kind, payload = msg
            try:
                result = state.run(payload) if kind == "run" else state.warm(payload)
                conn.send(("ok", result))
            except Exception as e:  # sent back and raised in the parent
                conn.send(("error", (_portable(e), traceback.format_exc())))


def _exit_with_parent(parent: int) -> None:
    """A worker whose collection was killed (SIGKILL, OOM) exits too, instead of finishing its episode
    as an orphan that would race a resumed run over the same temp folder."""
    try:  # Linux: the kernel signals us when the parent dies
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:  # elsewhere (and a race-free backstop): poll the parent id
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


class WorkerPool:
    """``workers`` spawned processes (spawn: pygame/SDL state does not survive fork reliably), each with its
    own :class:`WorkerState`. Use as a context manager; :meth:`map` runs jobs, results in completion order."""

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for i in range(workers):
            parent_end, child_end = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child_end, os.getpid()), name=f"collect-worker-{i}",
                               daemon=True)
            proc.start()
            child_end.close()
            self._conns.append(parent_end)
            self._procs.append(proc)

    @property
    def size(self) -> int:
        return len(self._procs)

    def warm(self, sim_cfgs: Iterable[Any]) -> None:
        """Build every worker's simulators for ``sim_cfgs`` (SimConfigs, e.g. ``CollectConfig.sim_config(sc)``
        per scenario) now (waits until all are ready)."""
        sim_cfgs = list(sim_cfgs)
        for c in self._conns:
            c.send(("warm", sim_cfgs))
        for c in self._conns:
            self._receive(c)

    def map(self, jobs: Iterable[Any]) -> Iterator[Any]:
        """Run ``WorkerState.run(job)`` for every job, the next job to whichever worker is idle."""
        todo = list(jobs)[::-1]
        busy: set[Any] = set()
        for c in self._conns:
            if todo:
                c.send(("run", todo.pop()))
                busy.add(c)
        while busy:
            ready = wait([*busy, *(p.sentinel for p in self._procs)])
            for c in [r for r in ready if r in busy]:
                result = self._receive(c)
                busy.discard(c)
                if todo:
                    c.send(("run", todo.pop()))
                    busy.add(c)
                yield result
            self._check_alive()

    def _receive(self, conn: Any) -> Any:
        try:
            status, payload = conn.recv()
        except EOFError:
            self._check_alive()
            raise WorkbenchError("a collect worker closed its pipe") from None
        if status == "error":
            err, tb = payload
            raise err from WorkbenchError(f"in the worker:\n{tb}")
        return payload

    def _check_alive(self) -> None:
        dead = [p for p in self._procs if not p.is_alive()]
        if dead:
            raise WorkbenchError(f"collect worker {dead[0].name} died (exit code {dead[0].exitcode}); finished "
                                 "episodes are kept, re-run the same command to resume")

    def close(self) -> None:
        for c, p in zip(self._conns, self._procs, strict=True):
            if p.is_alive():
                try:
                    c.send(None)
                except OSError:
                    pass
        for p in self._procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join()
        for c in self._conns:
            c.close()

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _portable(err: Exception) -> Exception:
    """``err`` if it survives pickling (LogError's keyword-only arguments do not), else a WorkbenchError
    (user-facing errors) or RuntimeError with its message."""
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:
        return (WorkbenchError if isinstance(err, WorkbenchError) else RuntimeError)(str(err))


def available_cpus() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
