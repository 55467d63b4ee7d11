"""Every command rejects an unknown ``key=value`` setting, naming the key and the known keys, before any work."""

from __future__ import annotations

from pathlib import Path

import pytest

from workbench.cli import COMMANDS, _load, build_parser, main, subcommands

REPO = Path(__file__).resolve().parents[1]
SPEC = str(REPO / "datasets" / "carla-tiny.yaml")

#: The smallest valid argv of each command (``{tmp}`` is a fresh folder). A new command needs a row here.
ARGV: dict[str, list[str]] = {
    "inspect": ["inspect", SPEC],
    "collect": ["collect", "--out", "{tmp}/c", "--episodes", "1", "--steps", "2", "--no-progress"],
    "build instruct": ["build", "instruct", "--spec", SPEC, "--out", "{tmp}/i"],
    "build contrastive": ["build", "contrastive", "--spec", SPEC, "--out", "{tmp}/c"],
    "build memory": ["build", "memory", "--spec", SPEC, "--out", "{tmp}/m"],
    "preview": ["preview", "{tmp}/none"],
    "bench read": ["bench", "read", "--out", "{tmp}/r.json", "--no-synthetic", "--no-projection"],
    "bench collect": ["bench", "collect", "--out", "{tmp}/c.json", "--episodes", "1", "--steps", "2"],
    "bench build-instruct": ["bench", "build-instruct", "--out", "{tmp}/b.json", "--work-dir", "{tmp}/w"],
    "bench build-memory": ["bench", "build-memory", "--out", "{tmp}/m.json", "--records", "10"],
    "train": ["train", str(REPO / "recipes" / "scene_encoder_cpu.yaml"), "run.output_dir={tmp}/t"],
    "eval": ["eval", "retrieval", "--bank", "{tmp}/none", "--queries", "{tmp}/none", "--out", "{tmp}/e"],
    "export": ["export", "model", "{tmp}/none", "--out", "{tmp}/x"],
    "bench train-encoder": ["bench", "train-encoder", "--out", "{tmp}/t.json"],
    "bench retrieval": ["bench", "retrieval", "--out", "{tmp}/r.json", "--sizes", "100"],
    "bench train-llm": ["bench", "train-llm", "--out", "{tmp}/l.json", "--steps", "1"],
    "bench llm-sampling": ["bench", "llm-sampling", "--data", "{tmp}/none", "--out", "{tmp}/s.json", "--steps", "1"],
    "bench train-vlm": ["bench", "train-vlm", "--out", "{tmp}/v.json", "--steps", "1"],
    "drive": ["drive", "--bundle", "{tmp}/none", "--out", "{tmp}/d"],
    "bench drive": ["bench", "drive", "--bundle", "{tmp}/none", "--out", "{tmp}/d.json"],
}


def _commands() -> list[str]:
    """Every command; a module whose subcommands differ in taking key=value settings (``TAKES_OVERRIDES``, a
    set of names) counts each of its subcommands as a command of its own."""
    parsers = subcommands(build_parser())
    out = []
    for name, target in COMMANDS.items():
        subs = {name: target} if isinstance(target, str) else {f"{name} {k}": v for k, v in target.items()}
        for full, module in subs.items():
            mod = _load(module)
            if mod is None:
                continue
            if isinstance(getattr(mod, "TAKES_OVERRIDES", False), bool):
                out.append(full)
            else:
                p = parsers[name] if isinstance(target, str) else subcommands(parsers[name])[full.split()[-1]]
                out += [f"{full} {k}" for k in subcommands(p)]
    return out


def test_every_command_has_a_row():
    assert sorted(set(_commands()) - set(ARGV)) == []


@pytest.mark.parametrize("command", _commands())
def test_unknown_key_is_rejected(command, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in ARGV[command]] + ["typo=1"]
    assert main(argv) != 0
    err = capsys.readouterr().err
    assert "typo" in err and "known" in err, err
    assert not any(tmp_path.iterdir()), "work started before the typo was reported"
