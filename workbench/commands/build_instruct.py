"""``workbench build instruct``: critical-object (summary + elaboration) and DriveLM QA dialogues for the VLM."""

from __future__ import annotations

import argparse
import json

HELP = "build VLM instruction data (messages + images JSONL, Parquet, dataset_info.json) from driving logs"

def add_arguments(p: argparse.ArgumentParser) -> None:
    from workbench.commands._common import add_log_input_arguments, add_task_arguments

    add_log_input_arguments(p)
    add_task_arguments(p)
    p.add_argument("--out", required=True, help="output folder (resumable; never replaced without overwrite=true)")
    p.add_argument("--config", help="YAML with InstructConfig fields (key=value overrides win)")
    p.add_argument("--workers", type=int, help="worker processes (shards in parallel); same output for any value")
    p.add_argument("--skip-bad", action="store_true", help="count bad records (unreadable image ...) and go on")
    p.epilog = ("key=value overrides: spec keys (split.val_fraction=0.3, options.X=...) go to the input spec, all "
                "others to the builder: mode=multi_view|multi_frame|drivelm_qa box_format=qwen-vl|qwen2-vl|"
                "qwen2.5-vl|internvl cameras=[CAM_FRONT,CAM_FRONT_LEFT] image_size=448 resize_mode=square|longest "
                "num_frames=5 frame_hz=2 tokenizer=PATH cutoff_len=4096 min_pixels=3136 max_pixels=200704 seed=0 "
                "shard_size=200 elaborate=true include_empty=true policy.max_objects=5 policy.ttc_s=4 "
                "qa_turns_per_sample=12 overwrite=true. Example: workbench build instruct --spec "
                "datasets/nuscenes-mini.yaml --out data/instruct box_format=qwen2.5-vl --workers 2")


def run(args: argparse.Namespace) -> int:
    from workbench.builders.instruct import InstructConfig, build_instruct
    from workbench.commands._common import print_task_status, spec_from_args, split_overrides, tasks_from_args
    from workbench.config import load_config, load_yaml

    spec_over, builder_over = split_overrides(args.overrides)
    if args.workers is not None:
        builder_over.append(f"workers={args.workers}")
    if args.skip_bad:
        builder_over.append("skip_bad=true")
    spec = spec_from_args(args, spec_over)
    cfg = load_config(InstructConfig, args.config, builder_over)
    # DriveLM's value is its QA: default to dialogues from it (an explicit mode, e.g. multi_view, wins).
    explicit = any(o.startswith("mode=") for o in builder_over) or bool(args.config and "mode" in load_yaml(args.config))
    if spec.source == "drivelm" and not explicit:
        cfg.mode = "drivelm_qa"
    stats = build_instruct(spec, args.out, cfg, tasks=tasks_from_args(args))
    if print_task_status(stats):
        return 0
    print(f"samples: {json.dumps(stats['samples'])}; objects: {json.dumps(stats['objects_per_category'])}")
    if stats["dropped_over_cutoff"]:
        print(f"dropped over cutoff_len={cfg.cutoff_len}: {stats['dropped_over_cutoff']}")
    if stats["bad"]:
        print(f"bad records skipped: {stats['bad']} (listed in stats.json)")
    for w in stats["warnings"]:
        print(f"warning: {w}")
    print(f"wrote {args.out}")
    return 0
