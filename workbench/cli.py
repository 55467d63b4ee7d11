"""``workbench`` command line: ``workbench COMMAND [SUBCOMMAND] ...``.

The CLI only dispatches: each command lives in ``workbench/commands/<module>.py`` as
``add_arguments``/``run`` around a library function. ``main(argv)`` takes a list so tests call it in-process.

``key=value`` words are settings. A command module that takes them sets ``TAKES_OVERRIDES = True`` and hands
them to the strict config loader (``workbench.config``), which rejects unknown keys naming the known ones;
for every other command ``main`` rejects them here, before any work starts. A module with subcommands whose
subcommands differ sets ``TAKES_OVERRIDES`` to the set of the subcommand names that take them.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys

from workbench.errors import WorkbenchError

# command -> module, or command -> {subcommand: module}
COMMANDS: dict[str, str | dict[str, str]] = {
    "inspect": "inspect",
    "collect": "collect",
    "build": {"instruct": "build_instruct", "contrastive": "build_contrastive", "memory": "build_memory"},
    "preview": "preview",
    "train": "train",
    "eval": "evaluate",
    "export": "export",
    "drive": "drive",
    "bench": "bench",
}


def _load(module: str):
    try:
        return importlib.import_module(f"workbench.commands.{module}")
    except ModuleNotFoundError as e:
        if e.name == f"workbench.commands.{module}":
            return None  # not built yet: the command is simply not offered
        raise


def subcommands(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommand parsers of ``p`` by name (none for a command without subcommands)."""
    return {k: q for a in p._actions if isinstance(a, argparse._SubParsersAction) for k, q in a.choices.items()}


def _wire(p: argparse.ArgumentParser, mod) -> None:
    """Add ``mod``'s arguments to ``p`` and record how to run it and whether it takes ``key=value`` settings."""
    mod.add_arguments(p)
    takes = getattr(mod, "TAKES_OVERRIDES", False)
    p.set_defaults(_run=mod.run, _takes_overrides=takes is True, _prog=p.prog)
    for k, q in subcommands(p).items():  # a subcommand's defaults win over its parent's
        q.set_defaults(_prog=q.prog, **({} if isinstance(takes, bool) else {"_takes_overrides": k in takes}))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="workbench", description="LeapVAD Workbench: driving logs -> "
                                     "training data -> training -> evaluation -> export -> closed loop.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, target in COMMANDS.items():
        if isinstance(target, str):
            mod = _load(target)
            if mod is None:
                continue
            _wire(sub.add_parser(name, help=mod.HELP, description=mod.HELP), mod)
        else:
            mods = {k: _load(v) for k, v in target.items()}
            mods = {k: m for k, m in mods.items() if m is not None}
            if not mods:
                continue
            p = sub.add_parser(name, help=f"{name}: {', '.join(mods)}")
            subsub = p.add_subparsers(dest="subcommand", metavar="KIND", required=True)
            for k, mod in mods.items():
                _wire(subsub.add_parser(k, help=mod.HELP, description=mod.HELP), mod)
    return parser


def os_error_text(e: OSError) -> str:
    """One line for an OS error: what failed, on which path, and what to do. Outputs are written under temp
    names and renamed when complete, so nothing half-written is left to load as valid."""
    where = f": {e.filename}" if e.filename else ""
    what = e.strerror or str(e)
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        todo = "free disk space (or choose another output folder) and run the same command again: finished work is kept"
    elif e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        todo = "the folder is not writable: choose another output folder or fix its permissions"
    else:
        todo = "nothing was left half-written under a final name; fix the cause and run the same command again"
    return f"{what}{where} ({todo})"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    # Positional key=value overrides are collected here so every command accepts them the same way.
    bad = [e for e in extra if "=" not in e or e.startswith("-")]
    if bad:
        parser.error(f"unrecognized arguments: {' '.join(bad)}")
    args.overrides = list(getattr(args, "overrides", None) or []) + extra
    if args.overrides and not args._takes_overrides:
        keys = sorted({o.split("=", 1)[0] for o in args.overrides})
        print(f"error: unknown key(s) {keys} for `{args._prog}`; known: [] (it takes no key=value settings, only "
              f"the flags in `{args._prog} --help`)", file=sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except WorkbenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # Output piped into a reader that closed early (`| head`): stop quietly, like other Unix tools.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as e:  # disk full, permissions, ...: one line, not a traceback
        print(f"error: {os_error_text(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
