"""``workbench bench build-instruct``: build throughput against a cv2 decode+resize+encode floor."""

from __future__ import annotations

import argparse
import json

HELP = "benchmark build instruct (samples/s, images/s) against the cv2 image floor at 1 and 2 workers"
TAKES_OVERRIDES = True  # key=value settings go to the strict config loader


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--input", help="a native log to build (default: a synthetic 3-camera log)")
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    p.add_argument("--episodes", type=int, default=4, help="synthetic log: episodes")
    p.add_argument("--frames", type=int, default=20, help="synthetic log: frames per episode")
    p.add_argument("--width", type=int, default=1600, help="synthetic log: image width, px")
    p.add_argument("--height", type=int, default=900, help="synthetic log: image height, px")
    p.add_argument("--repeats", type=int, default=3, help="interleaved build + floor rounds; medians reported")
    p.add_argument("--work-dir", help="where the outputs go (default: a temp folder)")
    p.add_argument("--json", action="store_true", help="print JSON only")
    p.add_argument("--out", default="bench/build-instruct.json", help="JSON output path")


def run(args: argparse.Namespace) -> int:
    from workbench.bench.instruct import bench_build_instruct
    from workbench.builders.instruct import InstructConfig
    from workbench.config import load_config
    from workbench.fileio import write_json_atomic

    load_config(InstructConfig, {}, args.overrides)  # a typo fails here, before the synthetic log is written

    res = bench_build_instruct(args.input, workers=tuple(int(w) for w in args.workers.split(",")),
                               n_episodes=args.episodes, n_frames=args.frames, width=args.width,
                               height=args.height, overrides=args.overrides, work_dir=args.work_dir,
                               repeats=args.repeats)
    path = write_json_atomic(args.out, res)
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"{res['samples']} samples, {res['images']} images ({res['input']}); medians of {res['repeats']} rounds")
    for r in res["runs"]:
        print(f"workers={r['workers']}: {r['samples_per_s']:.2f} samples/s, {r['images_per_s']:.2f} images/s; "
              f"floor {r['floor_images_per_s']:.2f} images/s, ratio {r['ratio']:.3f}; same-decode floor "
              f"{r['floor_same_decode_images_per_s']:.2f} images/s, ratio {r['ratio_same_decode']:.3f}")
    if "speedup" in res:
        print(f"speedup {res['runs'][0]['workers']}->{res['runs'][-1]['workers']} workers: {res['speedup']:.2f}x")
    print(f"wrote {path}")
    return 0
