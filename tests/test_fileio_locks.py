"""One writer per output: a build, a collection or a drive log held by another run fails at once, naming its
PID, and writes nothing; the tasks of one job array share a folder; a killed holder never wedges the next run."""

from __future__ import annotations

import os

import pytest

from workbench.agent.memory_config import MemoryConfig
from workbench.builders.contrastive import ContrastiveConfig, build_contrastive
from workbench.builders.memory.bank import build_memory
from workbench.config import load_config
from workbench.fileio import InUseError, OutputLock, output_lock
from workbench.logs.spec import adhoc_spec
from workbench.sim.recorder import CollectConfig, collect
from workbench.testing.drive_logs import write_synthetic_logs


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    logs = write_synthetic_logs(tmp_path_factory.mktemp("locks") / "logs", 4, 12, crash_every=2)
    return adhoc_spec("native", str(logs), overrides=["split.val_fraction=0.5"])


def _refused(out, build) -> None:
    with OutputLock(out):  # another run holds the folder
        with pytest.raises(InUseError, match=rf"{out.name} is in use by PID {os.getpid()}"):
            build()
    assert not out.exists() or not any(out.iterdir())  # nothing written


def test_a_held_build_folder_is_refused(spec, tmp_path):
    _refused(tmp_path / "c", lambda: build_contrastive([spec], tmp_path / "c", ContrastiveConfig(), progress=False))
    _refused(tmp_path / "m", lambda: build_memory(spec, tmp_path / "m", MemoryConfig()))
    cfg = load_config(CollectConfig, None, ["episodes=1", "sim.steps=3"])
    _refused(tmp_path / "s", lambda: collect(cfg, tmp_path / "s", progress=False))
    # released: the same builds now run
    assert build_memory(spec, tmp_path / "m", MemoryConfig())["records"] > 0


def test_tasks_of_one_array_share_a_folder_and_exclude_a_whole_build(tmp_path):
    out = tmp_path / "shared"
    with output_lock(out, 2, 0), output_lock(out, 2, 1):  # both tasks at once
        with pytest.raises(InUseError):
            output_lock(out, 2, 0).__enter__()  # the same task twice
        with pytest.raises(InUseError):
            OutputLock(out).acquire()  # a one-machine build into the folder
    with output_lock(out):
        with pytest.raises(InUseError):
            output_lock(out, 2, 1).__enter__()


def test_a_bank_killed_between_stats_and_manifest_resumes(spec, tmp_path):
    out = tmp_path / "b"
    build_memory(spec, out, MemoryConfig())
    ref = (out / "bank.jsonl").read_bytes()
    (out / "manifest.json").unlink()  # killed after stats.json, before the manifest (written last)
    assert (out / "stats.json").exists()
    build_memory(spec, out, MemoryConfig())  # not "finished": it completes
    assert (out / "manifest.json").exists() and (out / "bank.jsonl").read_bytes() == ref


def test_a_task_lock_never_sweeps_the_shared_folder(tmp_path):
    # Another task of the array is writing its episode under a staging name: a task's lock must keep it.
    out = tmp_path / "out"
    (out / ".ep-00002.partial").mkdir(parents=True)
    with output_lock(out, 3, 0):
        pass
    assert (out / ".ep-00002.partial").is_dir()
