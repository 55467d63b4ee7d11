"""Record simulated episodes into the native frame-folder format; parallel, resumable collection; stats.

Episode ``i`` of a collection with base seed ``S`` has its own seed ``episode_seed(S, i)``, scenario
``scenarios[i % len(scenarios)]`` and policy ``policies[(i // len(scenarios)) % len(policies)]`` (so every
scenario gets every policy), so a result never depends on the number of workers, on the cluster tasks
(``num_tasks`` / ``task_index``: task I of N collects only the I-th contiguous range of episodes) or on
resuming. Each episode is written atomically (``EpisodeWriter``: temp folder + rename); a re-run skips
finished episodes and redoes unfinished ones. ``collect_config.yaml`` beside the episodes records the
settings and ``sim_fingerprint.json`` the simulator code (:mod:`workbench.sim.fingerprint`); a re-run with
different settings into the same folder is refused rather than mixing two datasets.
``stats.json`` is written by whichever task finds every planned episode finished.

One episode is recorded by :func:`workbench.sim.episode.record_episode`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from workbench.config import check, load_yaml, save_config, to_dict
from workbench.errors import ConfigError
from workbench.fileio import output_lock
from workbench.logs.native import FRAMES_FILE, finished_episode_dirs
from workbench.sim.episode import EpisodeTask
from workbench.sim.fingerprint import FINGERPRINT_FILE, record_fingerprint
from workbench.sim.highway import SimConfig
from workbench.sim.policies import policy_cycle
from workbench.sim.presets import SCENARIO_NAMES, SCENARIO_PRESETS
from workbench.sim.presets import sim_config as preset_sim_config
from workbench.sim.stats import write_stats
from workbench.sim.workers import WorkerPool, WorkerState

log = logging.getLogger(__name__)

CONFIG_FILE = "collect_config.yaml"


@dataclass
class CollectConfig:
    """A collection: ``episodes`` episodes cycling through ``scenarios``, seeds derived from ``seed``."""

    scenarios: list[str] = field(default_factory=lambda: ["highway"])
    episodes: int = 4
    seed: int = 0
    policy: str = "expert"  # expert | teacher | random | mix (= expert,teacher) | a comma list, cycled
    sim: SimConfig = field(default_factory=SimConfig)  # every episode's settings; its scenario comes from scenarios

    def validate(self) -> None:
        bad = [s for s in self.scenarios if s not in SCENARIO_NAMES]
        if bad or not self.scenarios:
            raise ConfigError(f"scenario(s) {bad or self.scenarios} not in {list(SCENARIO_NAMES)}")
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.sim.scenario != SimConfig.scenario:
            raise ConfigError("sim.scenario is set by scenarios (--scenario), not sim")

        policy_cycle(self.policy)
        self.sim_config(self.scenarios[0])  # checks the sim fields

    def sim_config(self, scenario: str) -> SimConfig:
        """The settings of ``scenario``'s episodes: a preset (``dilu``, ...) fixes its own traffic and steps
        over ``sim`` (``workbench.sim.presets``)."""
        if scenario in SCENARIO_PRESETS:
            fields = {k: v for k, v in dataclasses.asdict(self.sim).items() if k != "scenario"}
            return check(preset_sim_config(scenario, **fields))
        return check(replace(self.sim, scenario=scenario))


def episode_seed(base_seed: int, index: int) -> int:
    """A 31-bit seed for episode ``index``, independent of every other episode's."""
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1)[0] & 0x7FFFFFFF)


def plan(cfg: CollectConfig) -> list[EpisodeTask]:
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


def _check_config(out: Path, cfg: CollectConfig) -> None:
    path = out / CONFIG_FILE
    if not path.exists():
        return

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
    this call and 1 runs in this process. The folder is locked for the run (another collection into it, other
    than a task of the same job array, fails at once naming its PID)."""
    check(cfg)
    with output_lock(out_dir, num_tasks, task_index):
        return _collect(cfg, Path(out_dir), workers, progress, num_tasks, task_index, pool)


def _collect(cfg: CollectConfig, out: Path, workers: int, progress: bool, num_tasks: int, task_index: int,
             pool: WorkerPool | None) -> dict[str, Any]:
    from tqdm import tqdm

    mine = task_range(cfg.episodes, num_tasks, task_index)
    out.mkdir(parents=True, exist_ok=True)
    _check_config(out, cfg)
    save_config(cfg, out / CONFIG_FILE)
    differs = record_fingerprint(out)  # beside the settings: which simulator code recorded the episodes
    if differs:
        log.warning("%s: resuming under other simulator code than %s records: %s; the episodes recorded now may "
                    "not replay like the earlier ones", out, FINGERPRINT_FILE, differs)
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
