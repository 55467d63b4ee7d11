"""``workbench drive --bundle BUNDLE --sim highway --scenario ... --episodes N --seed S --out RUN``: the closed loop
(:func:`workbench.runner.loop.drive`)."""

from __future__ import annotations

import argparse

HELP = "drive a bundle in closed loop (highway-env, 2 Hz) against the expert / teacher / k=0 / random baselines"
TAKES_OVERRIDES = True  # key=value settings go to the strict config loader (DriveConfig fields, llm.*)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", required=True, help="a `workbench export bundle` folder")
    p.add_argument("--sim", default="highway", choices=["highway"], help="simulator (only highway-env)")
    p.add_argument("--scenario", help="highway | merge | roundabout | intersection, or DiLu's protocol dilu | "
                                      "dilu-l5d2.5 | dilu-l5d3 (fixed traffic, 30 decisions); a comma list cycled "
                                      "over episodes, or 'all' (the four scenarios; default highway)")
    p.add_argument("--episodes", type=int, help="episodes per configuration (default 4; the same seeds for each)")
    p.add_argument("--seed", type=int, help="base seed (default 0)")
    p.add_argument("--steps", type=int, help="decisions per episode at most (2 Hz; default 40)")
    p.add_argument("--rounds", type=int, help="reflection rounds: reflection-on configurations re-drive their "
                                              "failed seeds N times with the grown memory (default 0)")
    p.add_argument("--configs", help="comma list of configurations (default all: expert, teacher, random, fast_k0, "
                                     "fast_tokens, fast_text, fast_tokens_reflect)")
    p.add_argument("--endpoint", help="ask an OpenAI-compatible server (…/v1) instead of the bundle's LLM in-process")
    p.add_argument("--memory-log", help="where reflection appends experiences (default BUNDLE/memory/appended.jsonl)")
    p.add_argument("--out", required=True, help="run folder; re-run the same command to resume")
    p.add_argument("--no-progress", action="store_true")
    p.epilog = ("key=value overrides set DriveConfig fields: llm.deadline_s=5 llm.max_new_tokens=128 "
                "llm.model=NAME k=3 queue_m=10 check_hashes=false plots=false control=pid pid.lon_kp=1.95 "
                "reflection=llm reflection_llm.base_url=URL/v1 reflection_llm.model=NAME")


def drive_config_from_args(args: argparse.Namespace):
    from workbench.config import deep_merge, from_dict, parse_overrides
    from workbench.runner.config import DriveConfig
    from workbench.sim import SCENARIOS

    data: dict = {"bundle": args.bundle, "out": args.out}
    if args.scenario:
        data["scenarios"] = list(SCENARIOS) if args.scenario == "all" else \
            [s.strip() for s in args.scenario.split(",") if s.strip()]
    for name in ("episodes", "seed", "steps", "rounds"):
        if getattr(args, name) is not None:
            data[name] = getattr(args, name)
    if args.configs:
        data["configs"] = [c.strip() for c in args.configs.split(",") if c.strip()]
    if args.memory_log:
        data["memory_log"] = args.memory_log
    if args.endpoint:
        data["llm"] = {"backend": "endpoint", "base_url": args.endpoint}
    data = deep_merge(data, parse_overrides(args.overrides or []))
    return from_dict(DriveConfig, data, "drive")


def run(args: argparse.Namespace) -> int:
    from workbench.runner.loop import drive

    cfg = drive_config_from_args(args)
    res = drive(cfg, progress=not args.no_progress)
    for name, c in res["configs"].items():
        print(f"{name:<22} success {c['success_rate']:.2f}  collisions {c['collisions']}  mean steps "
              f"{c['mean_steps']:.1f}  speed {c['mean_speed_mps']:.1f} m/s  fallback {c['fallback_rate']:.2f}  "
              f"appended {c['appended_experiences']}")
    print(f"wrote {cfg.out}/results.json, report.md, steps/ and the figures")
    return 0
