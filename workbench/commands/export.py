"""``workbench export KIND ...``: ``model``: the fast-system LLM as a from_pretrained folder."""

from __future__ import annotations

import argparse
import json

HELP = ("export: model (the fast-system LLM as a from_pretrained folder: merged weights or adapter, tokenizer, ...), "
        "bundle (encoder + memory + fast LLM for the closed loop), tokens (bank scene tokens for fewshot.tokens=)")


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
    b = sub.add_parser("bundle", help="encoder run + memory bank + fast LLM -> one verified folder for `workbench drive`",
                       description="Write BUNDLE/ with manifest.json (sha256 of every file, versions, prompt, "
                                   "retrieval settings, training configs), the encoder, the bank with scene tokens "
                                   "recomputed with this encoder, and the merged fast LLM.")
    b.add_argument("--encoder", required=True, help="scene-encoder run folder (encoder.safetensors + encoder.yaml)")
    b.add_argument("--memory", required=True, help="memory build folder (bank.jsonl; its logs must be readable)")
    b.add_argument("--llm", required=True, help="fast_llm run folder, or a `workbench export model` folder")
    b.add_argument("--vlm", help="optional VLM folder (copied and recorded; the runner does not use it yet)")
    b.add_argument("--out", required=True, help="bundle folder (must be empty unless --overwrite)")
    b.add_argument("--k", type=int, default=None,
                   help="memories retrieved per decision (default: the k the LLM was trained on; another value is "
                        "recorded in the manifest as differing from training)")
    b.add_argument("--index", choices=("exact", "faiss"), default="exact", help="retrieval index stored in the bundle")
    b.add_argument("--dtype", choices=("float32", "float16"), default="float32",
                   help="precision of the stored weights and scene tokens (float16: half the size; the runner "
                        "computes in float32)")
    b.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    b.add_argument("--smoke-data", help="SFT DIR[:split] for the LLM export's smoke check")
    b.set_defaults(_export=_run_bundle)
    t = sub.add_parser("tokens", help="embed every record of a memory bank with an encoder run -> .npy "
                                      "(the file `build memory ... fewshot.tokens=FILE` takes)")
    t.add_argument("--encoder", required=True, help="scene-encoder run folder")
    t.add_argument("--memory", required=True, help="memory build folder")
    t.add_argument("--out", required=True, help="output .npy (rows aligned with bank.jsonl)")
    t.set_defaults(_export=_run_tokens)


def _run_model(args: argparse.Namespace) -> int:
    from workbench.export.model import export_model

    info = export_model(args.run, args.out, args.merge, overwrite=args.overwrite, smoke_data=args.smoke_data,
                        require_parse=args.require_parse)
    print(json.dumps(info, indent=1))
    print(f"wrote {args.out}")
    return 0


def _run_bundle(args: argparse.Namespace) -> int:
    from workbench.bundle import summary_text
    from workbench.export.bundle import export_bundle

    manifest = export_bundle(args.encoder, args.memory, args.llm, args.out, vlm=args.vlm, k=args.k, index=args.index,
                             dtype=args.dtype, overwrite=args.overwrite, smoke_data=args.smoke_data)
    print(summary_text(manifest, args.out))
    print(f"wrote {args.out}")
    return 0


def _run_tokens(args: argparse.Namespace) -> int:
    from workbench.models.embed import write_bank_tokens

    print(json.dumps(write_bank_tokens(args.memory, args.encoder, args.out)))
    return 0


def run(args: argparse.Namespace) -> int:
    return args._export(args)
