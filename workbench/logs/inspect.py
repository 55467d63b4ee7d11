"""``inspect`` as a library function: summarise a log source and, with ``check``, validate it
(``workbench inspect`` prints what :func:`inspect` returns, formatted by :func:`format_problems`)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from workbench.errors import LogError
from workbench.logs.base import Problem, detect_source
from workbench.logs.check import check_episode, check_reader, summarize
from workbench.logs.spec import adhoc_spec, load_spec


def inspect(target: str, *, source: str | None = None, cameras: list[str] | None = None, check: bool = False,
            decode_images: bool = True, overrides: list[str] | None = None, progress: bool = True) -> dict:
    """The ``inspect`` command as a function: returns {"summary": ..., "problems": [...], "errors": n}."""
    if target.endswith((".yaml", ".yml")):
        spec = load_spec(target, overrides)
        if cameras:
            spec.cameras = cameras
    else:
        try:
            detected = source or detect_source(target)
        except LogError as e:
            if not (check and e.reason.startswith("malformed JSON")):
                raise
            # An existing JSON file that does not parse: under --check that is the finding, not a crash.
            return {"summary": None, "problems": [Problem.from_error(e).to_dict()], "errors": 1, "warnings": 0}
        spec = adhoc_spec(detected, target, cameras, overrides)
    if not check:
        return {"summary": summarize(spec.reader(), progress=progress)}
    # With --check a broken input (malformed JSON, a table that does not load, ...) is a problem to report,
    # with the rest of the result, not a crash: the reader's error names file, record and field.
    problems: list[Problem] = []
    try:
        reader = spec.reader()
    except LogError as e:
        problems.append(Problem.from_error(e))
        summary = None
    else:
        problems += check_reader(reader)
        seen: set[str] = set()
        # One pass: each episode is summarised and checked as it is read (tables load once, episodes stream once).
        summary = summarize(reader, progress=progress, problems=problems,
                            on_episode=lambda ep: problems.extend(check_episode(reader, ep, seen, decode_images)))
    unique = list({(p.severity, p.message, p.file, p.record, p.field): p for p in problems}.values())
    return {"summary": summary, "problems": [p.to_dict() for p in unique],
            "errors": sum(p.severity == "error" for p in unique),
            "warnings": sum(p.severity == "warning" for p in unique)}


MAX_SHOWN_PER_KIND = 10


def format_problems(problems: list[dict], max_per_kind: int = MAX_SHOWN_PER_KIND) -> str:
    """One line per problem, ``[severity] file:record:field: message``; past ``max_per_kind`` problems of one kind
    (same severity, file name and field) a count line stands for the rest (``--json`` lists them all)."""
    shown: Counter = Counter()
    lines = []
    for p in problems:
        kind = (p["severity"], Path(p["file"]).name if p["file"] else None, p["field"])
        shown[kind] += 1
        if shown[kind] <= max_per_kind:
            where = ":".join(str(x) for x in (p["file"], p["record"], p["field"]) if x is not None)
            lines.append(f"[{p['severity']}] {where}: {p['message']}")
    for (severity, name, fld), n in shown.items():
        if n > max_per_kind:
            what = ":".join(x for x in (name, fld) if x) or "other"
            lines.append(f"[{severity}] ... {n - max_per_kind} more {what} problem(s) like the above (--json lists all)")
    return "\n".join(lines)
