"""``workbench bench``: one command module whose subcommands are listed by ``--help``, each with its own
``--help``, refusing an unknown ``key=value`` with exit 2; the module loads no library code at import time."""

from __future__ import annotations

import subprocess
import sys

import pytest

from workbench.cli import main
from workbench.commands.bench import SUBCOMMANDS, TAKES_OVERRIDES

KINDS = ["read", "collect", "build-instruct", "build-memory", "train-encoder", "retrieval", "train-llm",
         "llm-sampling", "train-vlm", "drive"]


def _words(text: str) -> str:
    return " ".join(text.split())


def test_bench_help_lists_every_subcommand_with_its_help(capsys):
    assert list(SUBCOMMANDS) == KINDS
    with pytest.raises(SystemExit) as e:
        main(["bench", "--help"])
    assert e.value.code == 0
    out = _words(capsys.readouterr().out)
    for kind, (help_, _, _) in SUBCOMMANDS.items():
        assert f"{kind} {_words(help_)}" in out, kind


@pytest.mark.parametrize("kind", KINDS)
def test_each_subcommand_help_exits_0(kind, capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", kind, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: workbench bench {kind} ") and "--out" in out
    assert _words(SUBCOMMANDS[kind][0]) in _words(out)


def test_takes_overrides_names_subcommands():
    assert TAKES_OVERRIDES <= set(SUBCOMMANDS)


def test_unknown_key_is_refused_with_exit_2(tmp_path, capsys):
    # a subcommand without settings: refused by the CLI, naming the subcommand
    assert main(["bench", "read", "--out", str(tmp_path / "r.json"), "--no-synthetic", "--no-projection",
                 "typo=1"]) == 2
    err = capsys.readouterr().err
    assert "typo" in err and "`workbench bench read`" in err and "known: []" in err
    # a subcommand with settings: refused by the strict config loader, naming the known keys
    assert main(["bench", "build-instruct", "--out", str(tmp_path / "b.json"), "--work-dir", str(tmp_path / "w"),
                 "typo=1"]) == 2
    err = capsys.readouterr().err
    assert "typo" in err and "known" in err
    assert not any(tmp_path.iterdir()), "work started before the typo was reported"


def test_unknown_subcommand_and_missing_subcommand_exit_2(capsys):
    for argv in (["bench", "nope"], ["bench"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
    capsys.readouterr()


def test_bench_module_imports_no_library_code():
    code = ("import sys, workbench.cli as c; c.build_parser(); "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'transformers') "
            "or m.startswith('workbench.bench')); print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
