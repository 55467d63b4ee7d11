"""``workbench bench drive --bundle BUNDLE``: per-stage latency of the closed loop and the runner's overhead."""

from __future__ import annotations

import argparse
import json

HELP = "benchmark the closed loop: per-stage ms per step and the runner overhead excluding model calls (goal <= 5 ms)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", required=True, help="a `workbench export bundle` folder")
    p.add_argument("--configs", default="teacher,fast_tokens", help="configurations (default teacher,fast_tokens)")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--steps", type=int, default=10, help="decisions per episode at most (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="bench/drive.json", help="JSON output path")


def run(args: argparse.Namespace) -> int:
    from workbench.bench.drive import bench_drive
    from workbench.fileio import write_json_atomic

    res = bench_drive(args.bundle, configs=tuple(c.strip() for c in args.configs.split(",") if c.strip()),
                      episodes=args.episodes, steps=args.steps, seed=args.seed)
    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(args.out, res)}")
    return 0
