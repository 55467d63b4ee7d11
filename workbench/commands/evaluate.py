"""``workbench eval KIND ...``: evaluations. ``retrieval``: scene-encoder retrieval vs baselines."""

from __future__ import annotations

import argparse

HELP = "evaluate: retrieval (scene encoder P@k, balanced P@1, PR/AP, t-SNE vs baselines)"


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


def run(args: argparse.Namespace) -> int:
    return args._eval(args)
