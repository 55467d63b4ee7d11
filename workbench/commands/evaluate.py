"""``workbench eval KIND ...``: one subcommand per registered evaluation (:mod:`workbench.evaluate.registry`)."""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from workbench.evaluate.registry import EVALUATIONS, Evaluation

TAKES_OVERRIDES = True  # key=value settings go to the strict config loader
HELP = "evaluate: " + "; ".join(f"{e.name} ({e.help.split(':')[0]})" for e in EVALUATIONS.values())


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="eval_kind", metavar="KIND", required=True)
    for ev in EVALUATIONS.values():
        q = sub.add_parser(ev.name, help=ev.help, description=ev.description, epilog=ev.epilog)
        for f in ev.flags:
            q.add_argument(f.name, dest=f.field, required=f.required, help=f.help, metavar=f.metavar,
                           **({"action": "append", "default": []} if f.repeat else {}))
        q.add_argument("--config", help=f"YAML with {ev.config} fields (flags and key=value overrides win)")
        q.set_defaults(_eval=ev)


def run_evaluation(ev: Evaluation, settings: dict, overrides: list[str] | None = None) -> dict:
    """Load the evaluation's config from ``settings`` + ``key=value`` overrides and run it; returns results."""
    from workbench.config import load_config
    from workbench.errors import ConfigError

    mod = importlib.import_module(ev.module)
    cfg = load_config(getattr(mod, ev.config), settings, overrides or [])
    if ev.needs_one_of and not any(getattr(cfg, f) for f in ev.needs_one_of):
        raise ConfigError(f"eval {ev.name}: pass " + " or ".join(f"--{f}" for f in ev.needs_one_of))
    return getattr(mod, ev.run)(cfg)


def run(args: argparse.Namespace) -> int:
    from workbench.config import load_yaml

    ev: Evaluation = args._eval
    settings = load_yaml(args.config) if args.config else {}
    for f in ev.flags:
        value = getattr(args, f.field)
        if f.repeat:
            settings[f.field] = list(settings.get(f.field) or []) + value
        elif value is not None:
            settings[f.field] = value
    run_evaluation(ev, settings, args.overrides)
    print((Path(settings["out"]) / "report.md").read_text())
    print(f"wrote {settings['out']}")
    return 0
