"""Every evaluation, registered once: its ``workbench eval`` subcommand (help, flags), the module that runs it
and the keys its ``results.json`` always has.

An evaluation is a module of :mod:`workbench.evaluate` with a config dataclass and a function
``evaluate(cfg) -> dict`` that writes ``results.json`` + ``report.md`` under ``cfg.out``; an :class:`Evaluation`
entry in :data:`EVALUATIONS` makes it a subcommand. This module imports nothing heavy: the CLI reads it to build
its parser and imports the evaluation's module only when it runs.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Flag:
    """A command-line flag that sets one config field (``--bank`` -> ``bank``)."""

    name: str
    field: str
    help: str
    required: bool = False
    repeat: bool = False  # repeatable; appended to the field's list
    metavar: str | None = None


@dataclass(frozen=True)
class Evaluation:
    name: str
    module: str  # workbench.evaluate.<module>
    config: str  # its config dataclass
    run: str  # its evaluate(cfg) -> dict
    help: str
    description: str
    flags: tuple[Flag, ...]
    results_keys: frozenset[str]  # top-level keys every results.json of it has (the schema's fixed part)
    needs_one_of: tuple[str, ...] = ()  # config fields of which at least one must be set
    epilog: str = ""


_OUT = Flag("--out", "out", "output folder (results.json, report.md, figures)", required=True)

EVALUATIONS: dict[str, Evaluation] = {e.name: e for e in (
    Evaluation(
        "retrieval", "workbench.evaluate.retrieval", "RetrievalEvalConfig", "evaluate_retrieval",
        help="scene-encoder retrieval: P@1/P@k, chance, balanced P@1, PR + AP, t-SNE; the decision agreement of "
             "the top-3 and the score spread per method",
        description="Embed bank and queries with each encoder and the baselines, retrieve by cosine top-k (never "
                    "from the query's own episode), write results.json + report.md + PNGs.",
        flags=(Flag("--bank", "bank", "contrastive set DIR[:split] to retrieve from (default split train)", True),
               Flag("--queries", "queries", "contrastive set DIR[:split] of the queries (default split val)", True),
               Flag("--encoder", "encoders", "a trained encoder's run folder (repeatable: each is a row)",
                    repeat=True, metavar="RUN"),
               _OUT),
        results_keys=frozenset({"n_queries", "n_bank", "sigma_act", "chance", "constant", "methods"}),
        epilog="key=value overrides: baselines=[random,ego,ego_prev,text,untrained] ks=[1,3,5] sigma_act=0.04 "
               "(default: the set's own) steer_bins=20 max_pairs=1000000 tsne=false device=cpu"),
    Evaluation(
        "llm", "workbench.evaluate.llm", "LLMEvalConfig", "evaluate_llm",
        help="fast-system LLM: decision accuracy, per-class P/R, parse failures, latency, memory ablation "
             "(k=0 / text / ego / tokens / random)",
        description="Generate answers on held-out SFT examples (or score --predictions), parse '## Decision X', "
                    "write results.json + report.md + confusion.png.",
        flags=(Flag("--model", "model", "fast_llm run folder, its model/, or an exported model folder"),
               Flag("--data", "data", "SFT folder DIR[:split] (default split val)", True),
               _OUT,
               Flag("--predictions", "predictions", "JSONL {id, prediction[, setting]} of answers produced elsewhere"),
               Flag("--encoder", "encoder", "scene-encoder run: embeds the bank's frames for the tokens setting")),
        results_keys=frozenset({"n", "accuracy", "majority_class_rate", "parse_failure_rate", "per_class",
                                "confusion", "memory_ablation", "ablation_k", "prompt_version", "diagnostics"}),
        needs_one_of=("model", "predictions"),
        epilog="key=value overrides: bank=DIR tokens=FILE.npy ablation=[k0,tokens,text,ego,random] k=N "
               "memory_sizes=[90,900] max_examples=0 batch_size=8 latency_examples=32 max_new_tokens=320 "
               "device=cpu threads=0 seed=0"),
    Evaluation(
        "vlm", "workbench.evaluate.vlm", "VLMEvalConfig", "evaluate_vlm",
        help="VLM grounding: precision / recall / F1 of <ref>/<box> objects (IoU >= 0.5, Hungarian, per camera), "
             "ROUGE-L, unparseable rate, latency",
        description="Generate answers on held-out instruction samples (or score --predictions), parse every "
                    "<ref>In CAMERA, ...</ref><box>...</box> back to pixels, match to the reference answer's "
                    "objects, write results.json + report.md.",
        flags=(Flag("--model", "model", "VLM run folder, its model/, an export, or a Qwen2.5-VL / Qwen2-VL / "
                                        "InternVL checkpoint"),
               Flag("--data", "data", "instruction set DIR[:split] (default split val)", True),
               _OUT,
               Flag("--predictions", "predictions", "JSONL {id, prediction} of answers produced elsewhere")),
        results_keys=frozenset({"n", "precision", "recall", "f1"}),
        needs_one_of=("model", "predictions"),
        epilog="key=value overrides: turns=last|all iou_threshold=0.5 max_examples=0 batch_size=4 "
               "max_new_tokens=512 processor_pixels=auto|dataset|model device=cpu threads=0"),
)}
