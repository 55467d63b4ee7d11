"""``workbench bench retrieval``: ms/query of exact vs FAISS top-3 at 18.1k and 1M tokens, recall@3 of FAISS."""

from __future__ import annotations

import argparse
import json

HELP = "benchmark scene-token retrieval: ms/query exact vs bare numpy vs FAISS IVF at 18.1k and 1M 256-d entries"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", default="18100,1000000", help="comma-separated bank sizes (default 18100,1000000)")
    p.add_argument("--queries", type=int, default=32, help="queries per size, timed one at a time (default 32)")
    p.add_argument("--nlist", type=int, default=1024, help="FAISS IVF cells (default 1024)")
    p.add_argument("--nprobe", type=int, default=16, help="FAISS IVF cells visited per query (default 16)")
    p.add_argument("--seconds", type=float, default=2.0, help="minimum seconds per measurement (best pass kept)")
    p.add_argument("--out", default="bench/retrieval.json", help="JSON output path")


def run(args: argparse.Namespace) -> int:
    from workbench.bench.retrieval import bench_retrieval
    from workbench.fileio import write_json_atomic

    sizes = tuple(int(s) for s in args.sizes.split(",") if s.strip())
    res = bench_retrieval(sizes, queries=args.queries, nlist=args.nlist, nprobe=args.nprobe, min_seconds=args.seconds)
    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(args.out, res)}")
    return 0
