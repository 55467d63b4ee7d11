"""``workbench eval KIND ...``: evaluations. ``retrieval``: scene-encoder retrieval vs baselines; ``llm``: the
fast-system LLM's decisions and its memory ablation; ``vlm``: the VLM's grounded answers (P/R/F1, ROUGE-L)."""

from __future__ import annotations

import argparse
from typing import Any

TAKES_OVERRIDES = True  # key=value settings go to the strict config loader
HELP = ("evaluate: retrieval (scene encoder P@k, balanced P@1, PR/AP, t-SNE vs baselines), llm (decision accuracy, "
        "memory ablation), vlm (grounding P/R/F1, ROUGE-L)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="eval_kind", metavar="KIND", required=True)
    r = sub.add_parser("retrieval", help="scene-encoder retrieval: P@1/P@k, chance, balanced P@1, PR + AP, t-SNE",
                       description="Embed bank and queries with each encoder and the baselines, retrieve by "
                                   "cosine top-k (never from the query's own episode), write results.json + "
                                   "report.md + PNGs.")
    r.add_argument("--bank", required=True, help="contrastive set DIR[:split] to retrieve from (default split train)")
    r.add_argument("--queries", required=True, help="contrastive set DIR[:split] of the queries (default split val)")
    r.add_argument("--encoder", action="append", default=[], metavar="RUN",
                   help="a trained encoder's run folder (repeatable: each is a row)")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--config", help="YAML with RetrievalEvalConfig fields (key=value overrides win)")
    r.epilog = ("key=value overrides: baselines=[random,ego,text,untrained] ks=[1,3,5] sigma_act=0.04 "
                "steer_bins=20 max_pairs=1000000 tsne=false device=cpu")
    r.set_defaults(_eval=_run_retrieval)
    m = sub.add_parser("llm", help="fast-system LLM: decision accuracy, per-class P/R, parse failures, latency, "
                                   "memory ablation (k=0 / text / ego / tokens / random)",
                       description="Generate answers on held-out SFT examples (or score --predictions), parse "
                                   "'## Decision X', write results.json + report.md + confusion.png.")
    m.add_argument("--model", default="", help="fast_llm run folder, its model/, or an exported model folder")
    m.add_argument("--data", required=True, help="SFT folder DIR[:split] (default split val)")
    m.add_argument("--out", required=True, help="output folder")
    m.add_argument("--predictions", help="JSONL {id, prediction[, setting]} of answers produced elsewhere")
    m.epilog = ("key=value overrides: bank=DIR tokens=FILE.npy ablation=[k0,k3_text,k3_ego,k3_tokens,k3_random] "
                "max_examples=0 batch_size=8 latency_examples=32 max_new_tokens=320 device=cpu threads=0 seed=0")
    m.set_defaults(_eval=_run_llm)
    v = sub.add_parser("vlm", help="VLM grounding: precision / recall / F1 of <ref>/<box> objects (IoU >= 0.5, "
                                   "Hungarian, per camera), ROUGE-L, unparseable rate, latency",
                       description="Generate answers on held-out instruction samples (or score --predictions), "
                                   "parse every <ref>In CAMERA, ...</ref><box>...</box> back to pixels, match to "
                                   "the reference answer's objects, write results.json + report.md.")
    v.add_argument("--model", default="", help="VLM run folder, its model/, an export, or a Qwen2.5-VL / Qwen2-VL / InternVL checkpoint")
    v.add_argument("--data", required=True, help="instruction set DIR[:split] (default split val)")
    v.add_argument("--out", required=True, help="output folder")
    v.add_argument("--predictions", help="JSONL {id, prediction} of answers produced elsewhere")
    v.epilog = ("key=value overrides: turns=last|all iou_threshold=0.5 max_examples=0 batch_size=4 "
                "max_new_tokens=512 processor_pixels=auto|dataset|model device=cpu threads=0")
    v.set_defaults(_eval=_run_vlm)


def _run_retrieval(args: argparse.Namespace) -> int:
    from workbench.config import load_config, load_yaml
    from workbench.evaluate.retrieval import RetrievalEvalConfig, evaluate_retrieval

    base = load_yaml(args.config) if args.config else {}
    base = {**base, "bank": args.bank, "queries": args.queries, "out": args.out,
            "encoders": list(base.get("encoders", [])) + args.encoder}
    cfg = load_config(RetrievalEvalConfig, base, args.overrides)
    evaluate_retrieval(cfg)
    print((__import__("pathlib").Path(args.out) / "report.md").read_text())
    print(f"wrote {args.out}")
    return 0


def _run_generative(kind: str, config_cls: type, evaluate: Any, args: argparse.Namespace) -> int:
    """``eval llm`` / ``eval vlm``: a model to generate with, or answers made elsewhere (``--predictions``)."""
    from workbench.config import load_config
    from workbench.errors import ConfigError

    if not args.model and not args.predictions:
        raise ConfigError(f"eval {kind}: pass --model RUN_OR_DIR or --predictions FILE")
    base = {"model": args.model, "data": args.data, "out": args.out, "predictions": args.predictions}
    evaluate(load_config(config_cls, base, args.overrides))
    print((__import__("pathlib").Path(args.out) / "report.md").read_text())
    print(f"wrote {args.out}")
    return 0


def _run_llm(args: argparse.Namespace) -> int:
    from workbench.evaluate.llm import LLMEvalConfig, evaluate_llm

    return _run_generative("llm", LLMEvalConfig, evaluate_llm, args)


def _run_vlm(args: argparse.Namespace) -> int:
    from workbench.evaluate.vlm import VLMEvalConfig, evaluate_vlm

    return _run_generative("vlm", VLMEvalConfig, evaluate_vlm, args)


def run(args: argparse.Namespace) -> int:
    return args._eval(args)
