"""``workbench export KIND ...``: ``model``: the fast-system LLM as a from_pretrained folder."""

from __future__ import annotations

import argparse
import json

HELP = "export: model (the fast-system LLM as a from_pretrained folder: merged weights or adapter, tokenizer, ...)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="export_kind", metavar="KIND", required=True)
    m = sub.add_parser("model", help="fast-system LLM -> folder loadable with AutoModelForCausalLM.from_pretrained",
                       description="Write weights (merged with --merge, else the LoRA adapter + base path), "
                                   "tokenizer + chat template, generation config and the prompt version; reload "
                                   "and generate as a smoke check that fails loudly.")
    m.add_argument("run", help="fast_llm run folder (or its model/ / a checkpoint folder)")
    m.add_argument("--out", required=True, help="output folder (must be empty unless --overwrite)")
    m.add_argument("--merge", action="store_true", help="merge a LoRA adapter into its base weights")
    m.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    m.add_argument("--smoke-data", help="SFT DIR[:split] (a VLM run: instruct DIR[:split]) whose first example is "
                                        "the smoke-check prompt")
    m.add_argument("--require-parse", action="store_true",
                   help="fail when the smoke check's answer does not parse as '## Reasoning ... ## Decision X'")
    m.set_defaults(_export=_run_model)


def _run_model(args: argparse.Namespace) -> int:
    from workbench.export.model import export_model

    info = export_model(args.run, args.out, args.merge, overwrite=args.overwrite, smoke_data=args.smoke_data,
                        require_parse=args.require_parse)
    print(json.dumps(info, indent=1))
    print(f"wrote {args.out}")
    return 0


def run(args: argparse.Namespace) -> int:
    return args._export(args)
