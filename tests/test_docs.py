"""The documents are a manual: a short README, no development history, working links, and every measured figure
in docs/results.md with its date, commit and command."""

from __future__ import annotations

import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
RESULTS = DOCS / "results.md"

README_MAX_LINES = 400
#: Words of a lab notebook, not of a manual ("session-scoped" is pytest's fixture scope, not history).
HISTORY = re.compile(
    r"(?-i:\b[Ss]top \d+\b)(?!\.\d)|not adopted|this VM|the issue'?s goals?|earlier stops?|\bsession\b(?!-scoped)|we tried|"
    r"\bpreviously\b",
    re.IGNORECASE,
)
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
HEADING = re.compile(r"^(#{2,3}) (.+)$", re.MULTILINE)
FIGURE = re.compile(r"\b\d+\.\d+\b|\b\d+ ?%|\b\d+(?:\.\d+)? (?:min|ms|s)\b")
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
COMMIT = re.compile(r"commits? `[0-9a-f]{7,40}`")
COMMAND = re.compile(r"^\s*(?:workbench|python|make|torchrun|accelerate|bash) \S", re.MULTILINE)
INLINE_COMMAND = re.compile(r"`(?:workbench|python|make|torchrun|accelerate|bash) [^`]+`")


def doc_files() -> list[Path]:
    """Every manual page the history check reads: README, docs/, recipes/ (YAML, markdown, Slurm), eval/*.md."""
    files = [README, *sorted(DOCS.rglob("*.md")), *sorted(ROOT.glob("eval/*.md"))]
    files += sorted(p for p in (ROOT / "recipes").rglob("*")
                    if p.is_file() and p.suffix in (".yaml", ".yml", ".md", ".sbatch"))
    return files


def history_hits(path: Path, lines: list[tuple[int, str]]) -> list[str]:
    return [f"{path.relative_to(ROOT)}:{n}: {m.group(0)!r}" for n, text in lines for m in HISTORY.finditer(text)]


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines (at most {README_MAX_LINES})"


def test_no_history_words_in_docs():
    hits = []
    for path in doc_files():
        text = path.read_text(encoding="utf-8")
        hits += history_hits(path, list(enumerate(text.splitlines(), 1)))
    assert not hits, "development history in the manual:\n" + "\n".join(hits)


def test_relative_links_resolve():
    broken = []
    for path in [README, *sorted(DOCS.glob("*.md"))]:
        text = path.read_text(encoding="utf-8")
        # links inside code are not links
        text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
        text = re.sub(r"`[^`\n]*`", "", text)
        for target in LINK.findall(text):
            if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue  # http(s), mailto, in-page anchors
            rel = target.split("#", 1)[0]
            if not (path.parent / rel).exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
    assert not broken, "links to missing files:\n" + "\n".join(broken)


def result_entries() -> list[tuple[str, str]]:
    """(heading, body) of every `## ` / `### ` section of docs/results.md; a body ends at the next such heading."""
    text = RESULTS.read_text(encoding="utf-8")
    heads = list(HEADING.finditer(text))
    return [(h.group(2), text[h.end():(heads[i + 1].start() if i + 1 < len(heads) else len(text))])
            for i, h in enumerate(heads)]


def test_results_entries_carry_date_commit_command():
    assert RESULTS.exists()
    entries = result_entries()
    assert entries, "docs/results.md has no entries"
    missing = []
    for head, body in entries:
        if not FIGURE.search(body):
            continue  # a group heading or an entry without figures
        lacks = [what for what, ok in (("date (YYYY-MM-DD)", DATE.search(body)),
                                       ("commit (commit `abc1234`)", COMMIT.search(body)),
                                       ("command line", COMMAND.search(body) or INLINE_COMMAND.search(body)))
                 if not ok]
        if lacks:
            missing.append(f"{head}: no {', no '.join(lacks)}")
    assert not missing, "docs/results.md entries without provenance:\n" + "\n".join(missing)


def comment_and_docstring_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of every comment and docstring line of a Python file."""
    src = path.read_text(encoding="utf-8")
    out: list[tuple[int, str]] = []
    prev = tokenize.NEWLINE
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            out.append((tok.start[0], tok.string))
        elif tok.type == tokenize.STRING and prev in (tokenize.NEWLINE, tokenize.NL, tokenize.INDENT,
                                                      tokenize.DEDENT, tokenize.ENCODING):
            out += [(tok.start[0] + i, line) for i, line in enumerate(tok.string.splitlines())]
        if tok.type not in (tokenize.COMMENT, tokenize.NL):
            prev = tok.type
    return out


def code_history_hits() -> list[str]:
    hits = []
    for path in sorted([*ROOT.glob("workbench/**/*.py"), *ROOT.glob("tests/**/*.py")]):
        if path.name == "test_docs.py":
            continue  # this file names the words it looks for
        hits += history_hits(path, comment_and_docstring_lines(path))
    return hits


def test_no_history_words_in_code_docstrings():
    hits = code_history_hits()
    assert not hits, "development history in comments and docstrings:\n" + "\n".join(hits)


def test_readme_layout_table_matches_the_package():
    """Every package folder and top-level module of workbench/ has a row in the README's layout table, and every
    row names something that exists."""
    rows = [line for line in README.read_text().splitlines() if line.startswith("| `")]
    named = {m for line in rows for m in re.findall(r"`(workbench/[\w/.]+?)/?`", line.split("|")[1])}
    pkg = ROOT / "workbench"
    have = {f"workbench/{p.name}" for p in pkg.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    have |= {f"workbench/{p.name}" for p in pkg.glob("*.py") if p.name != "__init__.py"}
    assert have - named == set(), f"not in the README's layout table: {sorted(have - named)}"
    assert {n for n in named if not (ROOT / n).exists()} == set()

