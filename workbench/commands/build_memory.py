"""``workbench build memory``: the fast system's memory bank, its SFT examples and reflection prompts."""

from __future__ import annotations

import argparse

HELP = ("build the memory bank (D, ego text, reasoning R, decision S) from logs with a teacher "
        "(analytic | llm | import), optionally fast-system SFT examples (--fewshot) and reflection data (--reflection)")
TAKES_OVERRIDES = True  # key=value settings go to the strict config loader


def add_arguments(p: argparse.ArgumentParser) -> None:
    from workbench.commands._common import add_log_input_arguments, add_task_arguments

    add_log_input_arguments(p, required=False)
    add_task_arguments(p)
    p.add_argument("--mix", action="append", default=[], metavar="SPEC",
                   help="another dataset spec whose experiences join the bank (repeatable; ids are prefixed by "
                        "each spec's name, so names must differ)")
    p.add_argument("--out", required=True, help="output folder; re-run with the same arguments to resume")
    p.add_argument("--config", help="job YAML with `specs:` and `memory:` sections, e.g. a finished build's "
                                    "OUT/config.yaml (flags and key=value overrides win)")
    p.add_argument("--teacher", choices=["analytic", "llm", "import"], help="same as teacher=NAME (default analytic)")
    p.add_argument("--workers", type=int, help="same as workers=N")
    p.add_argument("--fewshot", action="store_true", help="also write SFT examples (same as fewshot.enabled=true)")
    p.add_argument("--reflection", action="store_true",
                   help="also write reflection prompts + corrected memories (same as reflection.enabled=true)")
    p.epilog = (
        "key=value overrides: spec keys (split.*, options.*) go to the input spec, the rest to MemoryConfig:\n"
        "  teacher=analytic|llm|import  analytic.FIELD=V llm.FIELD=V (that teacher's config; llm: the endpoint, ...)\n"
        "  import_path=FILE (teacher=import: a LeapAD memory file)  expert_labels=auto|always|never\n"
        "  stride=1 accident_horizon_s=1.0 description_key=description batch_size=32 workers=1 shard_size=8\n"
        "  policy.FIELD=V (critical objects, as in build instruct)  labels.FIELD=V (meta-action thresholds)\n"
        "  fewshot.enabled=true fewshot.k=3 fewshot.key=auto|tokens|text|ego fewshot.tokens=PATH.npy\n"
        "  reflection.enabled=true reflection.m=10 reflection.hz=1.0 reflection.add_to_bank=true  overwrite=true\n"
        "  reflection.verify=replay|physics (replay: a correction is written only when a replay of the episode\n"
        "   proves it avoids the accident)  max_teacher_failure_share=0.5 (fail the build above it)\n"
        "  export_leapad=true (also write leapad/memory.json + memory.npy in LeapAD's memory-bank layout)\n"
        "  (fewshot.key=text embeds every distinct D with all-MiniLM-L6-v2: ~60 texts/s on 2 free cores, the slow\n"
        "   step for big banks; fewshot.key=ego takes seconds)\n"
        "Example: workbench build memory --source native --input runs/collect --out data/memory --fewshot "
        "--reflection workers=2\n"
        "LLM teacher (the key is read from the environment variable NAMED by api_key_env, never written anywhere):\n"
        "  OPENAI_API_KEY=... workbench build memory --spec datasets/X.yaml --out data/memory teacher=llm \\\n"
        "    llm.base_url=https://api.openai.com/v1 llm.model=gpt-4o \\\n"
        "    llm.api_key_env=OPENAI_API_KEY llm.cache_dir=data/llm-cache")
    p.formatter_class = argparse.RawDescriptionHelpFormatter


def run(args: argparse.Namespace) -> int:
    from workbench.builders.memory.bank import build_memory
    from workbench.commands._common import job_from_args, print_task_status, tasks_from_args
    from workbench.jobs import MemoryJob

    flags = [f"teacher={args.teacher}"] if args.teacher else []
    flags += [f"workers={args.workers}"] if args.workers is not None else []
    flags += ["fewshot.enabled=true"] if args.fewshot else []
    flags += ["reflection.enabled=true"] if args.reflection else []
    job = job_from_args(MemoryJob, args, "memory", flags, inputs_required=False)
    stats = build_memory(job.specs or None, args.out, job.memory, tasks=tasks_from_args(args))
    if print_task_status(stats):
        return 0
    b = stats.get("build", {})
    print(f"{stats['records']} experiences {stats['splits']} in {b.get('seconds')} s ({b.get('records_per_s')} records/s); "
          f"decisions {stats['decisions']}; teacher failures {stats['teacher_failed']}")
    if "fewshot" in stats:
        print(f"SFT examples: {stats['fewshot']['examples']} (k={stats['fewshot']['k']}) in "
              f"{stats['fewshot'].get('seconds')} s")
        if stats["fewshot"]["fewer_than_k"]:
            print(f"warning: {stats['fewshot']['fewer_than_k']} SFT examples have fewer than k="
                  f"{stats['fewshot']['k']} exemplars (exemplars come only from fewshot.pool_splits, never from "
                  "the query's own episode)")
    if "leapad_export" in stats:
        print(f"LeapAD layout: {stats['leapad_export']['records']} records in {stats['leapad_export']['path']} "
              f"({stats['leapad_export']['embedding']})")
    if "reflection" in stats:
        print(f"reflection prompts: {stats['reflection']['prompts']}")
    print(f"wrote {args.out}")
    return 0
