"""``workbench build instruct``: critical-object (summary + elaboration) and DriveLM QA dialogues for the VLM."""

from __future__ import annotations

import argparse
import json

HELP = "build VLM instruction data (messages + images JSONL, Parquet, dataset_info.json) from driving logs"
TAKES_OVERRIDES = True  # key=value settings go to the strict config loader


def add_arguments(p: argparse.ArgumentParser) -> None:
    from workbench.commands._common import add_log_input_arguments, add_task_arguments

    add_log_input_arguments(p, required=False)
    add_task_arguments(p)
    p.add_argument("--out", required=True, help="output folder (resumable; never replaced without overwrite=true)")
    p.add_argument("--config", help="job YAML with `spec:` and `instruct:` sections, e.g. a finished build's "
                                    "OUT/config.yaml (flags and key=value overrides win)")
    p.add_argument("--workers", type=int, help="worker processes (shards in parallel); same output for any value")
    p.add_argument("--skip-bad", action="store_true", help="count bad records (unreadable image ...) and go on")
    p.epilog = ("key=value overrides: spec keys (split.val_fraction=0.3, options.X=...) go to the input spec, all "
                "others to the builder (instruct.KEY=V works too): mode=multi_view|multi_frame|drivelm_qa (default "
                "multi_view for every source; DriveLM's QA dialogues are mode=drivelm_qa) box_format=qwen-vl|qwen2-vl|"
                "qwen2.5-vl|internvl cameras=[CAM_FRONT,CAM_FRONT_LEFT] image_size=448 resize_mode=aspect|square|longest max_empty_share=0.2 "
                "num_frames=5 frame_hz=2 tokenizer=PATH cutoff_len=4096 min_pixels=3136 max_pixels=200704 seed=0 "
                "shard_size=200 elaborate=true include_empty=true policy.max_objects=5 policy.ttc_s=4 "
                "qa_turns_per_sample=12 overwrite=true. Example: workbench build instruct --spec "
                "datasets/nuscenes-mini.yaml --out data/instruct box_format=qwen2.5-vl --workers 2. "
                "Rebuild from a finished output: workbench build instruct --config data/instruct/config.yaml "
                "--out data/instruct2")


def run(args: argparse.Namespace) -> int:
    from workbench.builders.instruct import build_instruct
    from workbench.commands._common import job_from_args, print_task_status, tasks_from_args
    from workbench.jobs import InstructJob

    flags = [f"workers={args.workers}"] if args.workers is not None else []
    flags += ["skip_bad=true"] if args.skip_bad else []
    job = job_from_args(InstructJob, args, "instruct", flags)
    stats = build_instruct(job.spec, args.out, job.instruct, tasks=tasks_from_args(args))
    if print_task_status(stats):
        return 0
    print(f"samples: {json.dumps(stats['samples'])}; objects: {json.dumps(stats['objects_per_category'])}")
    if stats["dropped_over_cutoff"]:
        print(f"dropped over cutoff_len={job.instruct.cutoff_len}: {stats['dropped_over_cutoff']}")
    if stats["bad"]:
        print(f"bad records skipped: {stats['bad']} (listed in stats.json)")
    for w in stats["warnings"]:
        print(f"warning: {w}")
    print(f"wrote {args.out}")
    return 0
