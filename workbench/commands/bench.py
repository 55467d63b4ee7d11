"""``workbench bench KIND ...``: benchmarks, each writing one JSON file (``--out``, default ``bench/KIND.json``).

``read``: reader load time and frames/s; ``collect``: the recorder vs the bare simulate+render loop, 1 vs N
workers; ``build-instruct``: build throughput vs a cv2 decode+resize+encode floor; ``build-memory``: memory-bank
records/s at 1 and N workers; ``train-encoder``: a scene-encoder step vs the backbone's forward+backward alone;
``retrieval``: ms/query of exact vs FAISS top-3, recall@3 of FAISS; ``train-llm`` / ``train-vlm``: collation vs
step time, tokens or samples/s, peak memory; ``llm-sampling``: padding and step time of the CPU LLM recipe per
sampling; ``drive``: per-stage latency of the closed loop and the runner's overhead.

Each subcommand is a ``_KIND_args(p)`` / ``_KIND(args)`` pair in :data:`SUBCOMMANDS`; the library is imported
only when one runs.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

#: the subcommands whose key=value settings go to a strict config loader; the others refuse them (exit 2)
TAKES_OVERRIDES = frozenset({"build-instruct", "train-encoder", "train-llm", "llm-sampling", "train-vlm"})


def _report(res: dict, out: str) -> int:
    """Print the result as JSON, write it to ``out``, say where."""
    from workbench.fileio import write_json_atomic

    print(json.dumps(res, indent=1))
    print(f"wrote {write_json_atomic(out, res)}")
    return 0


# -- read: workbench bench read [--spec S ...] [--devkit-python P] [--out bench/read.json] ----------------------
def _read_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--spec", action="append", help="dataset spec(s); default: every datasets/*.yaml whose input exists")
    p.add_argument("--datasets-dir", default="datasets")
    p.add_argument("--min-seconds", type=float, default=1.0, help="time each reader for at least this long")
    p.add_argument("--devkit-python", help="python of a venv with nuscenes-devkit (eval/devkit_venv.sh makes one), "
                                           "to time the devkit's projection in the same run")
    p.add_argument("--n-boxes", type=int, default=2000, help="boxes for the projection benchmark")
    p.add_argument("--no-projection", action="store_true")
    p.add_argument("--no-synthetic", action="store_true", help="skip the synthetic nuScenes/CARLA sets")
    p.add_argument("--nus-scenes", type=int, default=10, help="synthetic nuScenes scenes (40 samples, 6 cameras, "
                                                              "40 boxes per sample each)")
    p.add_argument("--carla-routes", type=int, default=4, help="synthetic CARLA routes (500 frames, 3 cameras each)")
    p.add_argument("--out", default="bench/read.json", help="JSON output path")


def _read(args: argparse.Namespace) -> int:
    from workbench.bench.read import bench_read, default_specs, format_bench
    from workbench.fileio import write_json_atomic
    from workbench.logs.spec import load_spec

    specs = [load_spec(s) for s in args.spec] if args.spec else default_specs(args.datasets_dir)
    res = bench_read(specs, min_seconds=args.min_seconds, projection=not args.no_projection,
                     devkit_python=args.devkit_python, n_boxes=args.n_boxes, synthetic=not args.no_synthetic,
                     nus_scenes=args.nus_scenes, carla_routes=args.carla_routes)
    path = write_json_atomic(args.out, res)
    print(format_bench(res))
    print(f"wrote {path}")
    return 0


# -- collect: the recorder vs the bare loop, 1 vs N warm workers (workbench.bench.collect.bench_collect) -------
def _collect_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="highway", help="scenario (default highway)")
    p.add_argument("--episodes", type=int, default=3, help="episodes per measurement (default 3)")
    p.add_argument("--steps", type=int, default=20, help="decision steps per episode (default 20)")
    p.add_argument("--image-size", default=None, help="WIDTHxHEIGHT (default: the scenario's view, 160x530 highway/merge, 630x530 junctions)")
    p.add_argument("--workers", type=int, default=2, help="workers for the parallel measurement (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="runs per episode and mode, keep the fastest (default 5)")
    p.add_argument("--parallel-episodes", type=int, default=16,
                   help="episodes of the 1-worker vs N-worker collection (default 16)")
    p.add_argument("--parallel-repeats", type=int, default=2, help="alternated runs of each, keep the best (default 2)")
    p.add_argument("--out", default="bench/collect.json", help="JSON output path")


def _collect(args: argparse.Namespace) -> int:
    from workbench.bench.collect import bench_collect
    from workbench.errors import ConfigError

    size = None
    if args.image_size:
        try:
            w, h = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise ConfigError(f"--image-size {args.image_size!r} is not WIDTHxHEIGHT") from None
        size = (w, h)
    return _report(bench_collect(args.scenario, episodes=args.episodes, steps=args.steps, image_size=size,
                                 workers=args.workers, seed=args.seed, repeats=args.repeats,
                                 parallel_episodes=args.parallel_episodes, parallel_repeats=args.parallel_repeats),
                   args.out)


# -- build-instruct: build throughput against a cv2 decode+resize+encode floor ---------------------------------
def _build_instruct_args(p: argparse.ArgumentParser) -> None:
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


def _build_instruct(args: argparse.Namespace) -> int:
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


# -- build-memory: memory-bank build throughput (records/s) at 1 and N workers --------------------------------
def _build_memory_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--records", type=int, default=20000, help="experiences to build (default 20000)")
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    p.add_argument("--frames-per-episode", type=int, default=100, help="frames per synthetic episode (default 100)")
    p.add_argument("--fewshot", choices=["text", "ego", "auto"],
                   help="also build the SFT examples with this retrieval key and time that step (fewshot_s)")
    p.add_argument("--out", default="bench/build-memory.json", help="JSON output path")


def _build_memory(args: argparse.Namespace) -> int:
    from workbench.bench.memory import bench_memory

    workers = tuple(int(w) for w in args.workers.split(",") if w.strip())
    return _report(bench_memory(args.records, workers, args.frames_per_episode, fewshot_key=args.fewshot), args.out)


# -- train-encoder: a scene-encoder training step vs the backbone's forward+backward alone ---------------------
def _train_encoder_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--recipe", default="recipes/scene_encoder_cpu.yaml",
                   help="recipe YAML whose model/moco/optim.batch_size are measured (default the CPU recipe)")
    p.add_argument("--batch-size", type=int, help="override the recipe's batch size")
    p.add_argument("--seconds", type=float, default=5.0, help="minimum seconds per measurement (best call kept)")
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    p.add_argument("--out", default="bench/train-encoder.json", help="JSON output path")


def _train_encoder(args: argparse.Namespace) -> int:
    from workbench.bench.encoder import bench_train_encoder
    from workbench.train.harness import load_recipe_config

    _, cfg = load_recipe_config(args.recipe, args.overrides)
    res = bench_train_encoder(cfg.model, cfg.moco, args.batch_size or cfg.optim.batch_size, args.seconds, args.device)
    res["recipe"] = args.recipe
    return _report(res, args.out)


# -- retrieval: ms/query of exact vs FAISS top-3 at 18.1k and 1M tokens, recall@3 of FAISS ----------------------
def _retrieval_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", default="18100,1000000", help="comma-separated bank sizes (default 18100,1000000)")
    p.add_argument("--queries", type=int, default=32, help="queries per size, timed one at a time (default 32)")
    p.add_argument("--nlist", type=int, default=1024, help="FAISS IVF cells (default 1024)")
    p.add_argument("--nprobe", type=int, default=16, help="FAISS IVF cells visited per query (default 16)")
    p.add_argument("--seconds", type=float, default=2.0, help="minimum seconds per measurement (best pass kept)")
    p.add_argument("--out", default="bench/retrieval.json", help="JSON output path")


def _retrieval(args: argparse.Namespace) -> int:
    from workbench.bench.retrieval import bench_retrieval

    sizes = tuple(int(s) for s in args.sizes.split(",") if s.strip())
    return _report(bench_retrieval(sizes, queries=args.queries, nlist=args.nlist, nprobe=args.nprobe,
                                   min_seconds=args.seconds), args.out)


# -- train-llm: collation vs step time, tokens/s, peak memory of the LLM recipes ---------------------------------
def _train_llm_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", help="SFT folder to train on (default: a tiny generated set)")
    p.add_argument("--steps", type=int, default=4, help="optimizer steps per run (default 4)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default; 1 on a shared machine)")
    p.add_argument("--out", default="bench/train-llm.json", help="JSON output path")
    p.epilog = "key=value overrides apply to the CPU recipe, e.g. model.scratch.hidden_size=64"


def _train_llm(args: argparse.Namespace) -> int:
    from workbench.bench.llm import bench_train_llm

    return _report(bench_train_llm(args.data, args.steps, args.overrides, args.threads), args.out)


# -- llm-sampling: padding and step time of the CPU recipe per sampling, side by side ----------------------------
def _llm_sampling_args(p: argparse.ArgumentParser) -> None:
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


def _llm_sampling(args: argparse.Namespace) -> int:
    from workbench.bench.llm_sampling import bench_sampling

    return _report(bench_sampling(args.data, args.steps, args.rounds, args.threads, args.overrides,
                                  parse_variants(args.variant)), args.out)


# -- train-vlm: collation vs step time, samples/s, peak memory of the VLM recipe per family ----------------------
def _train_vlm_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--family", action="append", choices=["qwen2.5-vl", "qwen2-vl", "internvl"],
                   help="family to run (repeatable; default: all three)")
    p.add_argument("--steps", type=int, default=4, help="optimizer steps per run (default 4)")
    p.add_argument("--batch", type=int, default=2, help="samples per step (default 2)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default; 1 on a shared machine)")
    p.add_argument("--model", help="a real checkpoint folder (needs one --family and --data)")
    p.add_argument("--data", help="instruct folder to train on (default: a tiny built set per family)")
    p.add_argument("--image-size", type=int, default=112, help="px of the tiny set's written images (default 112)")
    p.add_argument("--cameras", type=int, default=1, choices=[1, 2, 3], help="views per tiny sample (default 1)")
    p.add_argument("--out", default="bench/train-vlm.json", help="JSON output path")
    p.epilog = "key=value overrides apply to every run's recipe, e.g. lora.r=4 train.gradient_checkpointing=true"


def _train_vlm(args: argparse.Namespace) -> int:
    from workbench.bench.vlm import FAMILIES, REPO, bench_train_vlm
    from workbench.testing.tiny_vlm import RECIPE
    from workbench.train.harness import load_recipe_config

    families = tuple(args.family or FAMILIES)
    for fam in families:  # a typo in an override is reported before any model is built
        load_recipe_config(REPO / "recipes" / RECIPE[fam], [*args.overrides, "model.path=/x"])
    return _report(bench_train_vlm(families, args.steps, args.batch, args.threads, args.data, args.model,
                                   args.overrides, args.image_size, args.cameras), args.out)


# -- drive --bundle BUNDLE: per-stage latency of the closed loop and the runner's overhead ---------------------
def _drive_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", required=True, help="a `workbench export bundle` folder")
    p.add_argument("--configs", default="teacher,fast_tokens", help="configurations (default teacher,fast_tokens)")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--steps", type=int, default=10, help="decisions per episode at most (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lockstep", type=int, default=0, metavar="N",
                   help="instead: decisions/s of N episodes one by one vs side by side in lockstep (batched LLM)")
    p.add_argument("--out", default="bench/drive.json", help="JSON output path")


def _drive(args: argparse.Namespace) -> int:
    from workbench.bench.drive import bench_drive, bench_lockstep

    if args.lockstep:
        return _report(bench_lockstep(args.bundle, episodes=args.lockstep, steps=args.steps, seed=args.seed), args.out)
    return _report(bench_drive(args.bundle, configs=tuple(c.strip() for c in args.configs.split(",") if c.strip()),
                               episodes=args.episodes, steps=args.steps, seed=args.seed), args.out)


Adder = Callable[[argparse.ArgumentParser], None]
Runner = Callable[[argparse.Namespace], int]
#: subcommand -> (one-line help, its flags, its run function), in the order ``workbench bench --help`` lists them
SUBCOMMANDS: dict[str, tuple[str, Adder, Runner]] = {
    "read": ("reader load time and frames/s (bundled specs + synthetic full-scale sets); 2D projection vs "
             "nuscenes-devkit", _read_args, _read),
    "collect": ("benchmark collection: bare loop vs recorder side by side, frames/s per worker and with N workers, "
                "time shares", _collect_args, _collect),
    "build-instruct": ("benchmark build instruct (samples/s, images/s) against the cv2 image floor at 1 and 2 "
                       "workers", _build_instruct_args, _build_instruct),
    "build-memory": ("benchmark building the memory bank from synthetic logs: records/s at 1 and N workers",
                     _build_memory_args, _build_memory),
    "train-encoder": ("benchmark a scene-encoder MoCo step vs backbone forward+backward on the same batch (ratio, "
                      "images/s, peak memory)", _train_encoder_args, _train_encoder),
    "retrieval": ("benchmark scene-token retrieval: ms/query exact vs bare numpy vs FAISS IVF at 18.1k and 1M "
                  "256-d entries", _retrieval_args, _retrieval),
    "train-llm": ("benchmark LLM SFT training: collation time per step vs step time, tokens/s, peak memory (CPU "
                  "recipe, tiny LoRA)", _train_llm_args, _train_llm),
    "llm-sampling": ("benchmark the CPU LLM recipe's batching: padding share, attention cost and interleaved step "
                     "time for random order, mega-batches of 8 and transformers' group_by_length (or the --variant "
                     "overrides given)", _llm_sampling_args, _llm_sampling),
    "train-vlm": ("benchmark VLM LoRA SFT: collation time per step vs step time (goal <= 10%), samples/s, peak "
                  "memory (tiny Qwen2.5-VL, Qwen2-VL, InternVL; or one real checkpoint)", _train_vlm_args, _train_vlm),
    "drive": ("benchmark the closed loop: per-stage ms per step and the runner overhead excluding model calls "
              "(goal <= 5 ms)", _drive_args, _drive),
}
HELP = f"bench: {', '.join(SUBCOMMANDS)}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench_kind", metavar="KIND", required=True)
    for name, (help_, add, run_) in SUBCOMMANDS.items():
        q = sub.add_parser(name, help=help_.replace("%", "%%"), description=help_)  # argparse %-formats help
        add(q)
        q.set_defaults(_bench=run_)


def run(args: argparse.Namespace) -> int:
    return args._bench(args)
