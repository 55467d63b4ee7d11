"""One writer per output: a build, a collection or a drive log held by another run fails at once, naming its
PID, and writes nothing; the tasks of one job array share a folder; a killed holder never wedges the next run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from workbench.agent.memory_config import MemoryConfig
from workbench.builders.contrastive import ContrastiveConfig, build_contrastive
from workbench.builders.memory.bank import build_memory
from workbench.config import load_config
from workbench.fileio import TEMP_PLACES, InUseError, OutputLock, output_lock, sweep_stale_temps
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


_DEAD = 2**22 + 12345  # above Linux's largest pid_max: never a live process


def test_a_run_taking_its_output_sweeps_what_a_killed_run_left(tmp_path):
    # A killed collection: a torn settings file, a half-staged episode; a live writer's temp is kept.
    out = tmp_path / "sim"
    out.mkdir()
    (out / f".collect_config.yaml.tmp-{_DEAD}-7").write_text("torn")
    (out / ".highway-0-00000.partial" / "images").mkdir(parents=True)
    live = out / f".stats.json.tmp-{os.getppid()}"
    live.write_text("still being written")
    collect(load_config(CollectConfig, None, ["episodes=1", "sim.steps=3"]), out, progress=False)
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [live.name]
    assert (out / "highway-0-00000" / "frames.jsonl").is_file()


def test_the_sweep_lists_only_the_temp_places_never_image_folders(tmp_path, monkeypatch):
    out = tmp_path / "out"
    episode_images = out / "ep-00001" / "images" / "CAM_FRONT"  # thousands of these in a real collection
    episode_images.mkdir(parents=True)
    for i in range(5):
        (episode_images / f"{i:06d}.png").write_bytes(b"png")
    deep = episode_images / f".000005.png.tmp-{_DEAD}"
    deep.write_bytes(b"never looked at")
    stale = [out / f".stats.json.tmp-{_DEAD}", out / "shards" / f".train-00001.jsonl.tmp-{_DEAD}-3",
             out / "work" / "shards" / f".val-00000.done.tmp-{_DEAD}", out / "checkpoints" / f".step-8.pt.tmp-{_DEAD}",
             out / ".ep-00002.partial" / "frames.jsonl", out / ".model.partial" / "model.safetensors"]
    for p in stale:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("left by a killed run")
    kept = out / "shards" / "train-00001.jsonl"
    kept.write_text("final")
    listed, scandir = [], os.scandir

    def spy(path="."):  # os.walk lists with it too; an int is shutil.rmtree removing a staging folder
        if not isinstance(path, int):
            listed.append(Path(path).relative_to(out).as_posix())
        return scandir(path)

    monkeypatch.setattr(os, "scandir", spy)
    with OutputLock(out):
        pass
    monkeypatch.undo()
    assert not any(p.exists() for p in stale) and not (out / ".ep-00002.partial").exists()
    assert kept.read_text() == "final" and deep.exists()  # the image folder was never listed
    assert listed == [Path(out, p).relative_to(out).as_posix() for p in TEMP_PLACES]  # each place once, no more
    assert not any(p.startswith("ep-00001") for p in listed)
    assert sweep_stale_temps(out) == 0  # nothing left to sweep
