"""``workbench collect --sim highway``: record labelled driving episodes (expert, teacher or both) into the native format."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from workbench.errors import ConfigError

HELP = "collect labelled driving episodes from the highway-env simulator (native format, resumable, parallel)"
TAKES_OVERRIDES = True  # key=value settings go to the strict config loader


def add_arguments(p: argparse.ArgumentParser) -> None:
    # Flags default to None: an unset flag leaves the CollectConfig field (the library's default, or --config's).
    p.add_argument("--sim", default="highway", choices=["highway"], help="simulator (only highway-env)")
    p.add_argument("--config", help="YAML with CollectConfig fields, e.g. a finished collection's "
                                    "OUT/collect_config.yaml (flags and key=value overrides win)")
    p.add_argument("--scenario",
                   help="highway | merge | roundabout | intersection, a preset (dilu, dilu-l5d2.5, dilu-l5d3: DiLu's "
                        "highway-env setting), a comma list cycled over episodes, or 'all' (default highway)")
    p.add_argument("--episodes", type=int, help="number of episodes (default 4)")
    p.add_argument("--seed", type=int, help="base seed (default 0); episode i uses a seed derived from (seed, i)")
    p.add_argument("--out", required=True, help="output folder (one sub-folder per episode); re-run to resume")
    p.add_argument("--workers", type=int, default=1,
                   help="parallel worker processes (spawned); one per core is the most that helps")
    p.add_argument("--policy",
                   help="ego policy: expert (IDM + MOBIL), teacher (the rule table's meta-actions), random, "
                        "mix (= expert,teacher) or a comma list cycled over episodes (default expert)")
    p.add_argument("--num-tasks", type=int, default=None,
                   help="cluster tasks sharing this collection (default $SLURM_ARRAY_TASK_COUNT or 1)")
    p.add_argument("--task-index", type=int, default=None,
                   help="this task's index in [0, num-tasks): it collects only its range of episodes "
                        "(default $SLURM_ARRAY_TASK_ID or 0)")
    p.add_argument("--steps", type=int, help="decision steps per episode (2 Hz; default 40)")
    p.add_argument("--image-size", help="WIDTHxHEIGHT of the image (default: the scenario's view that shows what D names, 160x530 highway/merge, "
                        "630x530 roundabout/intersection at 5 px/m; world view 640x360)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.epilog = ("key=value overrides set CollectConfig fields, e.g. sim.view=world sim.pixels_per_metre=4 "
                "sim.vehicles=10 sim.deadlock_s=5 episodes=8. Re-collect a finished collection elsewhere: "
                "workbench collect --config runs/sim/collect_config.yaml --out runs/sim2")


def collect_config_from_args(args: argparse.Namespace):
    """The :class:`~workbench.sim.recorder.CollectConfig` of the command line (strict: a typo is an error)."""
    from workbench.config import load_config
    from workbench.sim import SCENARIOS
    from workbench.sim.recorder import CollectConfig

    flags: list[str] = []
    if args.scenario:
        names = list(SCENARIOS) if args.scenario == "all" else [s.strip() for s in args.scenario.split(",") if s.strip()]
        flags.append(f"scenarios=[{', '.join(names)}]")
    for name in ("episodes", "seed", "policy"):
        if getattr(args, name) is not None:
            flags.append(f"{name}={getattr(args, name)}")
    if args.steps is not None:
        flags.append(f"sim.steps={args.steps}")
    if args.image_size:
        try:
            w, h = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise ConfigError(f"--image-size {args.image_size!r} is not WIDTHxHEIGHT") from None
        flags += [f"sim.image_width={w}", f"sim.image_height={h}"]
    return load_config(CollectConfig, args.config, [*args.overrides, *flags])


def _task(args: argparse.Namespace) -> tuple[int, int]:
    """(num_tasks, task_index) from the flags, else from a Slurm job array's environment, else (1, 0)."""
    def env_int(name: str) -> int | None:
        v = os.environ.get(name)
        if v in (None, ""):
            return None
        try:
            return int(v)
        except ValueError:
            raise ConfigError(f"${name}={v!r} is not an integer") from None

    n = args.num_tasks if args.num_tasks is not None else env_int("SLURM_ARRAY_TASK_COUNT") or 1
    i = args.task_index if args.task_index is not None else env_int("SLURM_ARRAY_TASK_ID") or 0
    if args.task_index is None and args.num_tasks is None and n > 1:
        i -= env_int("SLURM_ARRAY_TASK_MIN") or 0  # arrays may start at 1
    return n, i


def run(args: argparse.Namespace) -> int:
    from workbench.sim.recorder import collect
    from workbench.sim.stats import STATS_FILE, format_stats

    cfg = collect_config_from_args(args)
    num_tasks, task_index = _task(args)
    summary = collect(cfg, args.out, workers=args.workers, progress=not args.no_progress, num_tasks=num_tasks,
                      task_index=task_index)
    lo, hi = summary["episode_range"]
    task = f" (task {task_index} of {num_tasks}: episodes {lo}..{hi - 1})" if num_tasks > 1 else ""
    print(f"collected {summary['written']} episode(s){task} ({summary['frames']} frames, {summary['frames_per_s']} "
          f"frames/s), {summary['skipped']} already finished, in {summary['out']}")
    if not summary["complete"]:
        print(f"{STATS_FILE} is written by the task that finishes the last episode")
        return 0
    stats = json.loads((Path(args.out) / STATS_FILE).read_text())
    print(format_stats(stats))
    if getattr(args, "verbose", False):
        print(json.dumps(summary, indent=1))
    return 0
