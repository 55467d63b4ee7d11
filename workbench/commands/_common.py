"""Arguments shared by every command that reads logs: ``--spec`` or ``--source/--input``, plus overrides."""

from __future__ import annotations

import argparse
import dataclasses
from typing import TypeVar

from workbench.config import deep_merge, from_dict, load_yaml, parse_overrides, to_dict
from workbench.errors import ConfigError
from workbench.logs.base import discover_readers
from workbench.logs.spec import DatasetSpec, adhoc_spec, load_spec

T = TypeVar("T")


class _Sources:
    """``--source`` choices: the registered readers' names, looked up (importing the readers) only when argparse
    checks a given value or prints the help, never when the parser is built."""

    def __contains__(self, name: object) -> bool:
        return name in discover_readers()

    def __iter__(self):
        return iter(sorted(discover_readers()))


SOURCES = _Sources()


def add_log_input_arguments(p: argparse.ArgumentParser, *, required: bool = True) -> None:
    g = p.add_argument_group("log input (a dataset spec, or a source and a path)")
    g.add_argument("--spec", help="dataset spec YAML (datasets/*.yaml)")
    g.add_argument("--source", choices=SOURCES, metavar="SOURCE", help="source type for an ad-hoc input: %(choices)s")
    g.add_argument("--input", help="path of the ad-hoc input")
    g.add_argument("--cameras", help="comma-separated camera names (default: the spec's, else all)")
    p.set_defaults(_log_input_required=required)


def spec_from_args(args: argparse.Namespace, overrides: list[str] | None = None) -> DatasetSpec | None:
    """The dataset spec named by ``--spec`` or ``--source/--input`` (``key=value`` overrides apply to it)."""
    cameras = args.cameras.split(",") if getattr(args, "cameras", None) else None
    if args.spec:
        if args.source or args.input:
            raise ConfigError("give either --spec or --source/--input, not both")
        spec = load_spec(args.spec, overrides)
        if cameras:
            spec.cameras = cameras
        return spec
    if args.source and args.input:
        return adhoc_spec(args.source, args.input, cameras, overrides)
    if args.source or args.input:
        raise ConfigError("--source and --input go together")
    if getattr(args, "_log_input_required", True):
        raise ConfigError("no log input: give --spec datasets/NAME.yaml or --source SOURCE --input PATH")
    return None


#: Top-level keys of a dataset spec; other key=value overrides configure the builder.
SPEC_KEYS = ("name", "source", "input", "options", "split")


def split_overrides(overrides: list[str] | None) -> tuple[list[str], list[str]]:
    """(spec overrides, builder overrides) by the top-level key of each ``key=value``."""
    spec, builder = [], []
    for o in overrides or []:
        (spec if o.split("=", 1)[0].split(".", 1)[0] in SPEC_KEYS else builder).append(o)
    return spec, builder


def job_from_args(cls: type[T], args: argparse.Namespace, section: str, builder_overrides: list[str] = (), *,
                  inputs_required: bool = True) -> T:
    """The job config of a build command (``workbench.jobs``): ``--config`` (a job YAML, e.g. a saved
    ``OUT/config.yaml``), then the log-input flags (``--spec`` or ``--source/--input``, ``--mix``: they replace
    the file's inputs), then ``key=value`` overrides: ``SECTION.K=V`` and ``spec.K=V`` as written, a bare spec key
    (``split.*``, ``options.*``, ...) to the (first) spec, any other bare key to ``SECTION``; then
    ``builder_overrides`` (from flags such as ``--workers``). Unknown keys are errors (``from_dict``)."""
    job_keys = {f.name for f in dataclasses.fields(cls)}
    inputs = "specs" if "specs" in job_keys else "spec"
    data = load_yaml(args.config) if getattr(args, "config", None) else {}
    spec_over, builder_over, job_over = [], [], []
    for o in args.overrides or []:
        top = o.split("=", 1)[0].split(".", 1)[0].strip()
        (job_over if top in job_keys else spec_over if top in SPEC_KEYS else builder_over).append(o)
    primary = bool(args.spec or args.source or args.input)  # spec_from_args applies spec_over and --cameras
    cli_specs = [to_dict(spec_from_args(args, spec_over))] if primary else []
    cli_specs += [to_dict(load_spec(m)) for m in getattr(args, "mix", None) or []]
    if cli_specs:  # the command line's inputs replace the file's
        data[inputs] = cli_specs if inputs == "specs" else cli_specs[0]
    if not primary and (spec_over or args.cameras):  # they apply to the first spec
        specs = data.get(inputs) if inputs == "specs" else [data.get(inputs)]
        if not specs or not isinstance(specs[0], dict):
            raise ConfigError("no log input: give --spec datasets/NAME.yaml, --source SOURCE --input PATH, or "
                              f"--config with a {inputs}: section")
        specs[0] = deep_merge(specs[0], parse_overrides(spec_over))
        if args.cameras:
            specs[0]["cameras"] = args.cameras.split(",")
        data[inputs] = specs if inputs == "specs" else specs[0]
    if inputs_required and not data.get(inputs):
        raise ConfigError("no log input: give --spec datasets/NAME.yaml, --source SOURCE --input PATH, or "
                          f"--config with a {inputs}: section")
    data[section] = deep_merge(data.get(section) or {}, parse_overrides([*builder_over, *builder_overrides]))
    data = deep_merge(data, parse_overrides(job_over))
    return from_dict(cls, data, getattr(args, "config", None) or "")
def add_task_arguments(p: argparse.ArgumentParser) -> None:
    """``--num-tasks/--task-index/--finalize``: one task of a cluster job array builds its shards only."""
    g = p.add_argument_group("cluster job arrays (default: SLURM_ARRAY_TASK_COUNT / SLURM_ARRAY_TASK_ID when set)")
    g.add_argument("--num-tasks", type=int, help="tasks sharing the build (shard k goes to task k %% N)")
    g.add_argument("--task-index", type=int, help="this task, 0-based")
    g.add_argument("--finalize", action="store_true",
                   help="build nothing; merge every task's shards and write the outputs (the last task does "
                        "this by itself)")


def tasks_from_args(args: argparse.Namespace):
    """The :class:`~workbench.builders.shards.Tasks` of the command line (Slurm array variables as defaults)."""
    from workbench.builders.shards import Tasks

    return Tasks.resolve(args.num_tasks, args.task_index, args.finalize)


def print_task_status(status: dict) -> bool:
    """Print a task's status when it did not merge; True when it did not (the command has nothing else to say)."""
    if status.get("complete", True):
        return False
    print(f"task {status['task_index']} of {status['num_tasks']} (0-based): built {status['shards_built']} shard(s); "
          f"{status['shards_done']}/{status['shards_total']} done in all; {status['note']}")
    return True
