"""``make demo``: the whole pipeline (collect -> build -> train -> eval -> export -> drive), on bundled samples and
freshly simulated logs.

Each stage is a plain CLI invocation (the same ``workbench.cli.main`` a user runs), so the demo doubles as
documentation of the commands. Outputs go to ``demo_out/``; a finished stage's output is kept and the
stage skipped on the next run (delete ``demo_out/`` or pass ``--fresh`` to start over).

``--full`` (``make demo DEMO_ARGS=--full``) runs the same stages at full size instead of demo size: the CPU
recipes as written (``recipes/scene_encoder_cpu.yaml``, ``recipes/fast_llm_cpu.yaml``), 32 collected episodes,
``eval llm`` on every held-out query with every ablation, and a drive of every configuration over 20 episodes of
30 steps. It writes to ``demo_out/full/`` (never mixing with demo-size outputs) and takes an hour or more on two
cores.
``--dry-run`` prints the commands only.

The last stage drives the **reference bundle** shipped in ``datasets/reference_bundle/`` (the CPU memory recipes
trained on 162 simulated episodes with DiLu's road; ``PROVENANCE.md`` there has the commands that made it): on
DiLu's highway the fast system decides with scene-token memories, and one reflection round re-drives the failed
seeds with the corrections the slow system wrote for them (``results.json["rounds"]``). The demo-size models
above show the commands; this one shows what the trained system does.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from workbench.cli import main as cli

REPO = Path(__file__).resolve().parents[1]
REFERENCE_BUNDLE = REPO / "datasets" / "reference_bundle"


@dataclass
class Stage:
    name: str
    argv: list[str]
    done_marker: str | None = None  # a path that exists once the stage has finished
    expect_rc: int = 0


#: The demo's drive: the baselines and the fast system with memory + reflection, 2 short episodes each. The
#: demo-size LLM (12 training steps) mostly answers unparseably, so its decisions are counted fallbacks (DC).
DEMO_DRIVE_CONFIGS = "expert,teacher,random,fast_k0,fast_tokens_reflect"
FULL_DRIVE_CONFIGS = "expert,teacher,random,fast_k0,fast_tokens,fast_text,fast_tokens_reflect"


@dataclass(frozen=True)
class Size:
    """What differs between the demo and ``--full``: key=value cuts of the recipes and the drive's size."""

    episodes: int  # collected episodes (a default; --episodes overrides it)
    encoder: list[str] = field(default_factory=list)  # overrides of recipes/scene_encoder_cpu.yaml
    llm: list[str] = field(default_factory=list)  # overrides of recipes/fast_llm_cpu.yaml
    eval_llm: list[str] = field(default_factory=list)
    drive_episodes: int = 2
    drive_steps: int = 10
    drive_configs: str = DEMO_DRIVE_CONFIGS
    drive: list[str] = field(default_factory=list)  # drive key=value settings
    reference_episodes: int = 6  # DiLu seeds the reference bundle drives (then one reflection round)
    reference_steps: int = 30  # decisions per episode (DiLu's success: 30 without a collision)


DEMO = Size(episodes=8, encoder=["optim.epochs=2"], llm=["run.max_steps=12"],
            eval_llm=["max_examples=6", "ablation=[k0,ego]", "max_new_tokens=64", "latency_examples=2"],
            drive=["llm.max_new_tokens=48"])
FULL = Size(episodes=32, drive_episodes=20, drive_steps=30, drive_configs=FULL_DRIVE_CONFIGS)


def stages(out: Path, *, episodes: int, workers: int, size: Size = DEMO) -> list[Stage]:
    ds = REPO / "datasets"
    sim = out / "sim"
    return [
        # --policy mix: expert (IDM + MOBIL) and teacher (rule table) episodes alternate, so the bank holds the
        # teacher's own decisions and its accidents, and --reflection below has accidents to reflect on (seed 5:
        # 2 of the first 4 episodes and 3 of the first 8 end in a collision).
        Stage("collect: highway-env driving, expert and teacher episodes (native logs)",
              ["collect", "--sim", "highway", "--scenario", "all", "--episodes", str(episodes), "--seed", "5",
               "--policy", "mix", "--out", str(sim), "--workers", str(workers), "--no-progress"],
              str(sim / "stats.json")),
        Stage("inspect --check: simulated logs", ["inspect", str(sim), "--check", "--no-decode"]),
        Stage("inspect --check: bundled DriveLM sample", ["inspect", str(ds / "drivelm-sample.yaml"), "--check"]),
        Stage("inspect --check: bundled nuScenes scene-0061 sample",
              ["inspect", str(ds / "nuscenes-scene0061.yaml"), "--check"]),
        Stage("inspect: bundled CARLA-style sample", ["inspect", str(ds / "carla-tiny.yaml")]),
        Stage("build instruct: multi-view summary + elaboration on DriveLM (6 cameras, CAN-bus ego speed)",
              ["build", "instruct", "--spec", str(ds / "drivelm-sample.yaml"), "--out",
               str(out / "instruct_drivelm_multiview"), "mode=multi_view", "box_format=qwen2.5-vl"],
              str(out / "instruct_drivelm_multiview" / "stats.json")),
        Stage("build instruct: DriveLM QA dialogues, every c-tag a ref + box (qwen2.5-vl boxes)",
              ["build", "instruct", "--spec", str(ds / "drivelm-sample.yaml"), "--out", str(out / "instruct_drivelm_qa"),
               "mode=drivelm_qa", "box_format=qwen2.5-vl"], str(out / "instruct_drivelm_qa" / "stats.json")),
        Stage("build instruct: multi-frame VLM data from the simulator",
              ["build", "instruct", "--source", "native", "--input", str(sim), "--out", str(out / "instruct_sim"),
               "mode=multi_frame", "box_format=internvl"], str(out / "instruct_sim" / "stats.json")),
        Stage("preview: multi-view instruction samples with boxes drawn",
              ["preview", str(out / "instruct_drivelm_multiview"), "--n", "8", "--out", str(out / "preview")],
              str(out / "preview" / "index.html")),
        Stage("build contrastive: ACT/ACC sets for the scene encoder",
              ["build", "contrastive", "--source", "native", "--input", str(sim), "--out", str(out / "contrastive")],
              str(out / "contrastive" / "stats.json")),
        Stage("build memory: memory bank + fast-system SFT examples + reflection",
              ["build", "memory", "--source", "native", "--input", str(sim), "--out", str(out / "memory"),
               "--teacher", "analytic", "--fewshot", "--reflection", "analytic.reasoning=stepwise",
               "fewshot.layout=terse"],
              str(out / "memory" / "stats.json")),
        *learning_stages(out, size),
        *closed_loop_stages(out, size),
        *reference_stages(out, size),
    ]


def learning_stages(out: Path, size: Size = DEMO) -> list[Stage]:
    """train -> eval -> export at demo size (seconds, not the recipes' minutes): the same commands and recipes as
    the full CPU runs in the README, cut short with key=value settings (``FULL``: not cut)."""
    full = "the CPU recipe as written"
    enc_tag, llm_tag = ("demo size: 2 epochs", "demo size: 12 steps") if size == DEMO else (full, full)
    recipes = REPO / "recipes"
    enc, llm = out / "runs" / "scene_encoder", out / "runs" / "fast_llm"
    return [
        Stage(f"train: scene encoder, MoCo in the ACT/ACC spaces ({enc_tag})",
              ["train", str(recipes / "scene_encoder_cpu.yaml"), f"data.dataset={out / 'contrastive'}",
               f"run.output_dir={enc}", *size.encoder, "run.progress=false"], str(enc / "encoder.safetensors")),
        Stage("eval retrieval: precision@k, PR curves, t-SNE vs random / ego / text / untrained baselines",
              ["eval", "retrieval", "--bank", f"{out / 'contrastive'}:train", "--queries", f"{out / 'contrastive'}:val",
               "--encoder", str(enc), "--out", str(out / "eval" / "retrieval")],
              str(out / "eval" / "retrieval" / "results.json")),
        Stage(f"train: fast-system LLM from scratch on the memory SFT examples ({llm_tag})",
              ["train", str(recipes / "fast_llm_cpu.yaml"), f"data.dataset={out / 'memory' / 'sft'}",
               f"run.output_dir={llm}", *size.llm, "run.progress=false"], str(llm / "summary.json")),
        Stage("eval llm: decision accuracy with and without memories"
              + (" (first 6 held-out queries)" if size.eval_llm else " (every held-out query)"),
              ["eval", "llm", "--model", str(llm), "--data", f"{out / 'memory' / 'sft'}:val", "--out",
               str(out / "eval" / "llm"), *size.eval_llm], str(out / "eval" / "llm" / "results.json")),
        Stage("export model: the fast LLM as a from_pretrained folder (reload + generate smoke check)",
              ["export", "model", str(llm), "--out", str(out / "export" / "fast_llm")],
              str(out / "export" / "fast_llm" / "config.json")),
    ]


def closed_loop_stages(out: Path, size: Size = DEMO) -> list[Stage]:
    """export bundle -> drive a few short episodes per configuration on the same seeds."""
    bundle, drive = out / "export" / "bundle", out / "drive"
    return [
        Stage("export bundle: encoder + memory bank (tokens recomputed with this encoder) + fast LLM, sha256-verified",
              ["export", "bundle", "--encoder", str(out / "runs" / "scene_encoder"), "--memory", str(out / "memory"),
               "--llm", str(out / "export" / "fast_llm"), "--out", str(bundle)], str(bundle / "manifest.json")),
        Stage("inspect --check: the bundle's manifest, every file's sha256", ["inspect", str(bundle), "--check"]),
        Stage("drive: closed loop at 2 Hz, fast system with memory + reflection vs expert / teacher / k=0 / random",
              ["drive", "--bundle", str(bundle), "--scenario", "highway", "--episodes", str(size.drive_episodes),
               "--steps", str(size.drive_steps), "--seed", "1", "--configs", size.drive_configs, "--out", str(drive),
               "--no-progress",
               f"memory_log={drive / 'appended.jsonl'}", *size.drive], str(drive / "results.json")),
    ]


#: The reference drive: episodes 30.. of DiLu base seed 100 (the seeds of docs/results.md's 50-seed run; its
#: episode 33 collides and its reflection round fixes it).
REFERENCE_SEED, REFERENCE_FIRST_EPISODE = 100, 30


def reference_stages(out: Path, size: Size = DEMO) -> list[Stage]:
    """Drive the shipped reference bundle (module docstring): its manifest checked, then DiLu's protocol with
    memories and one reflection round. The run's memory log is the demo's; the bundle is only read."""
    drive = out / "drive_reference"
    n = size.reference_episodes
    return [
        Stage("inspect --check: the reference bundle (datasets/reference_bundle), every file's sha256",
              ["inspect", str(REFERENCE_BUNDLE), "--check"]),
        Stage(f"drive: the reference bundle on DiLu's highway, {n} seeds, memories (k = 3, scene tokens) + one "
              "reflection round on the failed seeds",
              ["drive", "--bundle", str(REFERENCE_BUNDLE), "--scenario", "dilu", "--episodes", str(n),
               "--steps", str(size.reference_steps), "--seed", str(REFERENCE_SEED), "--rounds", "1",
               "--configs", "teacher,fast_tokens_reflect", "--out", str(drive), "--no-progress", f"batch={n}",
               f"memory_log={drive / 'appended.jsonl'}", f"first_episode={REFERENCE_FIRST_EPISODE}"],
              str(drive / "results.json")),
    ]


def run_demo(out: Path, *, episodes: int | None = None, workers: int = 2, fresh: bool = False, size: Size = DEMO,
             dry_run: bool = False) -> int:
    """Run every stage (module docstring); ``dry_run``: print the commands and run none."""
    plan = stages(out, episodes=episodes or size.episodes, workers=workers, size=size)
    if dry_run:
        for i, st in enumerate(plan, 1):
            print(f"=== [{i}] {st.name}\n$ workbench {' '.join(st.argv)}")
        return 0
    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    timings = []
    for i, st in enumerate(plan, 1):
        print(f"\n=== [{i}] {st.name}\n$ workbench {' '.join(st.argv)}", flush=True)
        if st.done_marker and Path(st.done_marker).exists():
            print(f"(already done: {st.done_marker})")
            continue
        t0 = time.time()
        rc = cli(st.argv)
        timings.append({"stage": st.name, "seconds": round(time.time() - t0, 1), "rc": rc})
        if rc != st.expect_rc:
            print(f"demo: stage failed with exit code {rc}", file=sys.stderr)
            return rc or 1
    summary = {"out": str(out), "total_seconds": round(time.time() - t_start, 1), "stages": timings}
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=1))
    print(f"\n=== demo finished in {summary['total_seconds']} s")
    for name, rel in (("simulated logs", "sim"), ("instruction data (DriveLM multi-view)", "instruct_drivelm_multiview"),
                      ("instruction data (DriveLM QA)", "instruct_drivelm_qa"),
                      ("instruction data (sim, multi-frame)", "instruct_sim"), ("label preview (open in a browser)",
                      "preview/index.html"), ("contrastive sets", "contrastive"), ("memory bank", "memory"),
                      ("scene-encoder run", "runs/scene_encoder"), ("retrieval report", "eval/retrieval/report.md"),
                      ("fast-LLM run", "runs/fast_llm"), ("decision-accuracy report", "eval/llm/report.md"),
                      ("exported fast LLM", "export/fast_llm"), ("export bundle", "export/bundle"),
                      ("closed-loop report", "drive/report.md"), ("continual-learning curve",
                      "drive/continual_learning.png"), ("drive latency per stage", "drive/latency.png"),
                      ("reference bundle's drive + rounds", "drive_reference/report.md")):
        if (out / rel).exists():
            print(f"  {name:<36} {out / rel}")
    print(f"  {'stage timings':<36} {out / 'demo_summary.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", help="output folder (default demo_out, with --full demo_out/full)")
    p.add_argument("--episodes", type=int, help=f"episodes to collect (default {DEMO.episodes}, with --full "
                                                 f"{FULL.episodes})")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--fresh", action="store_true", help="delete the output folder first")
    p.add_argument("--full", action="store_true", help="the full CPU recipes as written, more episodes (slow)")
    p.add_argument("--dry-run", action="store_true", help="print the stages' commands, run nothing")
    a = p.parse_args(argv)
    out = Path(a.out or ("demo_out/full" if a.full else "demo_out"))
    return run_demo(out, episodes=a.episodes, workers=a.workers, fresh=a.fresh, size=FULL if a.full else DEMO,
                    dry_run=a.dry_run)


if __name__ == "__main__":
    sys.exit(main())
