"""``workbench build contrastive``: contrastive ACT/ACC sets for the scene encoder (one record per frame)."""

from __future__ import annotations

import argparse
import json

HELP = "build contrastive ACT/ACC sets (frames + ego state + steer/brake labels, split by episode) for the scene encoder"
TAKES_OVERRIDES = True  # key=value settings go to the strict config loader


def add_arguments(p: argparse.ArgumentParser) -> None:
    from workbench.commands._common import add_log_input_arguments, add_task_arguments

    add_log_input_arguments(p, required=False)
    add_task_arguments(p)
    p.add_argument("--mix", action="append", default=[], metavar="SPEC",
                   help="another dataset spec to mix in (repeatable); weights: dataset_weights.NAME=W")
    p.add_argument("--out", required=True, help="output folder (built atomically; never replaced without overwrite=true)")
    p.add_argument("--config", help="job YAML with `specs:` and `contrastive:` sections, e.g. a finished build's "
                                    "OUT/config.yaml (flags and key=value overrides win)")
    p.epilog = ("key=value overrides: spec keys (split.val_fraction=0.3, options.X=...) go to the input spec, all "
                "others to the builder: --cameras A,B (or cameras=[A,B]) picks the record cameras (default: the front one); stride=2 sigma_act=0.04 steer_bins=20 balance=true "
                "balance_power=1.0 dataset_weights.carla=1 dataset_weights.nuscenes=1 format=parquet|jsonl "
                "require_images=true labels.speed_horizon_s=1.0 overwrite=true. Example: workbench build contrastive "
                "--spec datasets/carla.yaml --mix datasets/nuscenes-mini.yaml --out data/contrastive stride=2")


def run(args: argparse.Namespace) -> int:
    from workbench.builders.contrastive import build_contrastive
    from workbench.commands._common import job_from_args, print_task_status, tasks_from_args
    from workbench.jobs import ContrastiveJob

    # The reader loads --cameras and every record uses all of them, in this order.
    flags = [f"cameras=[{args.cameras}]"] if args.cameras else []
    job = job_from_args(ContrastiveJob, args, "contrastive", flags)
    stats = build_contrastive(job.specs, args.out, job.contrastive, tasks=tasks_from_args(args))
    if print_task_status(stats):
        return 0
    for split, st in stats["splits"].items():
        ch = st["chance_p_at_1"]
        print(f"{split}: {st['records']} records from {st['episodes']} episodes; chance-level P@1 (random "
              f"retrieval) ACT {ch['act']} ACC {ch['acc']}; positives/query ACT "
              f"{st['positive_fraction']['act']:.3f} ACC {st['positive_fraction']['acc']:.3f}; "
              f"near-duplicates {st['near_duplicate_rate']:.3f}")
    for w in stats["warnings"]:
        print(f"warning: {w}")
    if stats["skipped_frames"]:
        print(f"skipped frames: {json.dumps(stats['skipped_frames'])}")
    print(f"wrote {args.out}")
    return 0
