"""``workbench bench collect``: recorder throughput against the bare simulate+render loop, and collection with 1 vs
N warm workers (:func:`workbench.bench.collect.bench_collect`)."""

from __future__ import annotations

import argparse
import json

HELP = "benchmark collection: bare loop vs recorder side by side, frames/s per worker and with N workers, time shares"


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


def run(args: argparse.Namespace) -> int:
    from workbench.bench.collect import bench_collect
    from workbench.errors import ConfigError
    from workbench.fileio import write_json_atomic

    size = None
    if args.image_size:
        try:
            w, h = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise ConfigError(f"--image-size {args.image_size!r} is not WIDTHxHEIGHT") from None
        size = (w, h)
    res = bench_collect(args.scenario, episodes=args.episodes, steps=args.steps, image_size=size,
                        workers=args.workers, seed=args.seed, repeats=args.repeats,
                        parallel_episodes=args.parallel_episodes, parallel_repeats=args.parallel_repeats)
    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(args.out, res)}")
    return 0
