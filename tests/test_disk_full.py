"""A full disk is one line naming the path and what to do, a non-zero exit, and nothing that loads as valid."""

from __future__ import annotations

import errno

import pytest
import torch

from workbench.cli import main
from workbench.data import load_dataset_dir
from workbench.errors import LogError
from workbench.testing.drive_logs import write_synthetic_logs
from workbench.testing.tiny_contrastive import TINY_RECIPE, make_tiny_contrastive


def _full(path, *args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device", str(path))


@pytest.mark.parametrize("command", ["contrastive", "memory"])
def test_a_full_disk_stops_a_build_with_one_line(tmp_path, monkeypatch, capsys, command):
    logs = write_synthetic_logs(tmp_path / "logs", 2, 6)
    import workbench.builders.shards as shards

    monkeypatch.setattr(shards, "write_bytes_atomic", _full)
    out = tmp_path / "out"
    rc = main(["build", command, "--source", "native", "--input", str(logs), "--out", str(out)])
    text = capsys.readouterr().err
    err = [line for line in text.splitlines() if line.startswith("error:")]  # progress bars aside
    assert rc == 1 and len(err) == 1 and err[0].startswith("error: No space left on device: ")
    assert "free disk space" in err[0] and "Traceback" not in text and "skip" not in err[0]
    with pytest.raises(LogError):
        load_dataset_dir(out)  # nothing that loads as a finished build


def test_a_full_disk_while_checkpointing_is_one_line(tmp_path, monkeypatch, capsys):
    data = make_tiny_contrastive(tmp_path / "con", {"train": 2, "val": 1})

    def full(*args, **kwargs):  # what torch's zip writer raises on a full disk
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 123 vs 456")

    monkeypatch.setattr(torch, "save", full)
    recipe = tmp_path / "r.yaml"
    recipe.write_text("recipe: scene_encoder\n")
    overrides = [f"data.dataset={data}", f"run.output_dir={tmp_path / 'run'}", "optim.epochs=1",
                 *[f"model.{k}={v}" for k, v in TINY_RECIPE["model"].items()], "run.progress=false",
                 "run.tensorboard=false", "data.val_max_queries=0"]
    rc = main(["train", str(recipe), *overrides])
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert rc == 1 and len(err) == 1 and "could not write the checkpoint" in err[0] and "step-" in err[0]
    assert "free disk space" in err[0]
