"""``workbench bench llm-sampling``: padding and step time of the CPU recipe per sampling, side by side."""

from __future__ import annotations

import argparse
import json

TAKES_OVERRIDES = True  # key=value settings go to every variant's strict recipe config
HELP = ("benchmark the CPU LLM recipe's batching: padding share, attention cost and interleaved step time for "
        "random order, mega-batches of 8 and transformers' group_by_length (or the --variant overrides given)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="SFT folder (OUT/sft of workbench build memory)")
    p.add_argument("--steps", type=int, default=30, help="optimizer steps per timed run (default 30)")
    p.add_argument("--rounds", type=int, default=2, help="interleaved timing rounds (default 2)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default; 1 on a shared machine)")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE[,KEY=VALUE...]",
                   help="a variant to compare instead of the three samplings (repeatable; the first is the "
                        "baseline), e.g. --variant compact= --variant terse=data.dataset=TERSE/sft")
    p.add_argument("--out", default="bench/llm-sampling.json", help="JSON output path")
    p.epilog = "key=value overrides apply to every variant, e.g. model.scratch.hidden_size=64"


def parse_variants(specs: list[str]) -> dict[str, list[str]] | None:
    """``["a=", "b=x.y=1,x.z=2"]`` -> ``{"a": [], "b": ["x.y=1", "x.z=2"]}`` (None when no spec is given)."""
    from workbench.errors import ConfigError

    variants: dict[str, list[str]] = {}
    for spec in specs:
        name, sep, rest = spec.partition("=")
        overrides = [o for o in rest.split(",") if o]
        if not sep or not name or name in variants or any("=" not in o for o in overrides):
            raise ConfigError(f"--variant {spec!r}: expected a new NAME=KEY=VALUE[,KEY=VALUE...] (or NAME=)")
        variants[name] = overrides
    return variants or None


def run(args: argparse.Namespace) -> int:
    from workbench.bench.llm_sampling import bench_sampling
    from workbench.fileio import write_json_atomic

    res = bench_sampling(args.data, args.steps, args.rounds, args.threads, args.overrides,
                         parse_variants(args.variant))
    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(args.out, res)}")
    return 0
