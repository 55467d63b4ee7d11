"""``workbench inspect PATH_OR_SPEC [--check] [--json]``: prints :func:`workbench.logs.inspect.inspect`."""

from __future__ import annotations

import argparse
import json
import os
import sys

HELP = ("summarise a log source (auto-detected path or dataset spec), a built dataset folder or an export "
        "bundle; --check validates it (for a built folder or a bundle: every file's sha256)")
TAKES_OVERRIDES = True  # key=value settings go to the strict config loader


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", nargs="?", help="a log path (source auto-detected) or a dataset spec YAML")
    p.add_argument("--spec", help="a dataset spec YAML (same as giving it as TARGET)")
    p.add_argument("--input", help="a log path (same as giving it as TARGET)")
    p.add_argument("--source", help="source type, when auto-detection is not wanted")
    p.add_argument("--cameras", help="comma-separated camera names")
    p.add_argument("--check", action="store_true", help="validate images, values, timestamps, references")
    p.add_argument("--no-decode", action="store_true", help="with --check: test images exist, do not decode them")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")


def run(args: argparse.Namespace) -> int:
    from workbench.errors import ConfigError
    from workbench.logs.check import format_summary
    from workbench.logs.inspect import format_problems, inspect

    if args.target and "=" in args.target and (args.spec or args.input) and not os.path.exists(args.target):
        # argparse hands the first key=value to the optional positional; it is an override.
        args.overrides = [args.target, *args.overrides]
        args.target = None
    given = [t for t in (args.target, args.spec, args.input) if t]
    if len(given) != 1:
        raise ConfigError("inspect takes one of TARGET, --spec SPEC or --input PATH")
    args.target = given[0]
    if os.path.isfile(os.path.join(args.target, "manifest.json")) and os.path.isdir(os.path.join(args.target, "llm")):
        return _inspect_bundle(args)
    if os.path.isfile(os.path.join(args.target, "manifest.json")) or _unfinished_build(args.target):
        return _inspect_built(args)
    cameras = args.cameras.split(",") if args.cameras else None
    res = inspect(args.target, source=args.source, cameras=cameras, check=args.check,
                  decode_images=not args.no_decode, overrides=args.overrides, progress=not args.json)
    if args.json:
        json.dump(res, sys.stdout, indent=1)
        print()
    else:
        if res["summary"] is not None:
            print(format_summary(res["summary"]))
        if args.check:
            if res["problems"]:
                print(format_problems(res["problems"]))
            print(f"check: {res['errors']} error(s), {res['warnings']} warning(s)")
    return 1 if args.check and res["errors"] else 0


def _unfinished_build(path: str) -> bool:
    return any(os.path.isdir(os.path.join(path, *p)) for p in (("shards",), ("work", "shards")))


def _inspect_built(args: argparse.Namespace) -> int:
    """A built dataset folder (``workbench build``): its manifest; ``--check`` verifies every file's sha256. An
    unfinished or changed build is an error (exit 2) naming the file."""
    from workbench.data import load_dataset_dir
    from workbench.errors import ConfigError

    if args.overrides:
        raise ConfigError(f"inspect DATASET takes no key=value settings, got {args.overrides}")
    ds = load_dataset_dir(args.target, verify_hashes=args.check)
    m = ds.manifest
    summary = {"builder": m["builder"], "counts": m["counts"], "files": len(m["files"]),
               "bytes": sum(f["bytes"] for f in m["files"].values()), "workbench_version": m["workbench_version"],
               "prompt_version": m.get("prompt_version")}
    if args.json:
        json.dump(summary, sys.stdout, indent=1)
        print()
    else:
        print(f"built dataset  {args.target}  (builder {summary['builder']}, workbench {summary['workbench_version']})")
        print(f"splits         {summary['counts']}")
        print(f"files          {summary['files']} ({summary['bytes'] / 1e6:.1f} MB), sha256 in manifest.json")
        print(f"check: {'every file matches its sha256' if args.check else 'every file present with its size'}")
    return 0


def _inspect_bundle(args: argparse.Namespace) -> int:
    """An export bundle (``workbench export bundle``): the manifest summary; ``--check`` verifies every hash."""
    from workbench.bundle import summary_text, verify_bundle
    from workbench.errors import ConfigError

    if args.overrides:
        raise ConfigError(f"inspect BUNDLE takes no key=value settings, got {args.overrides}")
    manifest = verify_bundle(args.target, check_hashes=args.check)
    if args.json:
        json.dump({k: v for k, v in manifest.items() if k != "files"}, sys.stdout, indent=1, default=str)
        print()
    else:
        print(summary_text(manifest, args.target))
        print(f"check: {'every file matches its sha256' if args.check else 'sizes, versions and dimensions verified'}")
    return 0
