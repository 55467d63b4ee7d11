"""Cluster scale-out: N tasks (separate processes, as a Slurm array runs them) give the bytes of a 1-task build."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from workbench.builders.shards import ItemOutput, Tasks, WorkItem, run_shards
from workbench.errors import ConfigError
from workbench.logs.native import write_episode
from workbench.logs.schema import Camera
from workbench.testing.camera_logs import make_synthetic_log
from workbench.testing.drive_logs import synthetic_episode, write_synthetic_logs

REPO = Path(__file__).resolve().parents[2]
# Build state that only a job array writes (who claimed the merge) and wall-clock timings differ by design.
NOT_COMPARED = {"shards/finalize.claim", "work/shards/finalize.claim", "timings.json"}


def tree_digest(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.relative_to(root).as_posix() not in NOT_COMPARED}


def cli(*args: str, env: dict | None = None) -> subprocess.Popen:
    # A test run inside a Slurm array must not make the "single" builds tasks of it.
    full_env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_ARRAY_")}
    full_env.update(PYTHONPATH=str(REPO), **(env or {}))
    return subprocess.Popen([sys.executable, "-m", "workbench.cli", *args], cwd=REPO, env=full_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def run_array(build_args: list[str], n: int = 3) -> list[str]:
    """Start the n tasks at once (they race for the merge, as on a cluster) and wait for all."""
    procs = [cli(*build_args, "--num-tasks", str(n), "--task-index", str(i)) for i in range(n)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    for p, o in zip(procs, outs, strict=True):
        assert p.returncode == 0, o
    return outs


def single(build_args: list[str]) -> str:
    p = cli(*build_args)
    out = p.communicate(timeout=300)[0]
    assert p.returncode == 0, out
    return out


def contrastive_logs(root: Path, n: int = 7) -> Path:
    img = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    for e in range(n):
        ep = synthetic_episode(f"ep{e:03d}", 12, seed=e, lane_change=e % 2 == 1)
        for f in ep.frames:
            f.cameras = {"CAM_FRONT": Camera("CAM_FRONT", "x.png", 32, 24)}
        write_episode(ep, root, images={f.index: {"CAM_FRONT": img} for f in ep.frames})
    return root


def test_tasks_resolve_from_slurm_environment():
    assert Tasks.resolve(env={}) == Tasks(1, 0)
    assert Tasks.resolve(env={"SLURM_ARRAY_TASK_COUNT": "4", "SLURM_ARRAY_TASK_ID": "2"}) == Tasks(4, 2)
    # --array=1-3: ids 1..3, indices 0..2
    assert Tasks.resolve(env={"SLURM_ARRAY_TASK_COUNT": "3", "SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_MIN": "1"}) \
        == Tasks(3, 2)
    assert Tasks.resolve(5, 1, env={"SLURM_ARRAY_TASK_COUNT": "4", "SLURM_ARRAY_TASK_ID": "2"}) == Tasks(5, 1)
    assert Tasks.resolve(finalize=True, env={}).finalize_only
    with pytest.raises(ConfigError, match="task-index"):
        Tasks(3, 3)
    with pytest.raises(ConfigError, match="needs --num-tasks"):
        Tasks.resolve(None, 1, env={})
    with pytest.raises(ConfigError, match="overwrite"):
        Tasks(2, 0).check_overwrite(True)


def _double(x: int) -> ItemOutput:
    return ItemOutput([{"x": x * 2}], {"n": 1})


def test_task_owns_every_kth_shard_and_last_one_merges(tmp_path):
    items = [WorkItem(f"i{k:02d}", "train", k) for k in range(10)]
    kw = {"fingerprint": "f", "shard_size": 2, "progress": False}
    st0 = run_shards(tmp_path, items, _double, tasks=Tasks(3, 0), **kw)
    assert st0["complete"] is False and st0["shards_built"] == 2 and st0["shards_total"] == 5  # shards 0 and 3
    with pytest.raises(ConfigError, match=r"3 of 5 shards are not built.*train-00001, train-00002, train-00004"):
        run_shards(tmp_path, items, _double, tasks=Tasks(finalize_only=True), **kw)
    assert run_shards(tmp_path, items, _double, tasks=Tasks(3, 2), **kw)["shards_done"] == 3
    last = run_shards(tmp_path, items, _double, tasks=Tasks(3, 1), **kw)
    assert last["complete"] and last["splits"] == {"train": 10}
    assert [json.loads(x)["x"] for x in (tmp_path / "train.jsonl").read_text().splitlines()] == list(range(0, 20, 2))
    # The merge was claimed: a rerun of a task never merges twice; --finalize does, with the same bytes.
    assert run_shards(tmp_path, items, _double, tasks=Tasks(3, 1), **kw)["complete"] is False
    before = (tmp_path / "shards" / "index.json").read_bytes()
    assert run_shards(tmp_path, items, _double, tasks=Tasks(finalize_only=True), **kw)["complete"]
    assert (tmp_path / "shards" / "index.json").read_bytes() == before


def test_instruct_three_tasks_equal_one(tmp_path):
    logs = make_synthetic_log(tmp_path / "logs", n_episodes=5, n_frames=4, width=160, height=90)
    args = ["build", "instruct", "--source", "native", "--input", str(logs), "shard_size=3", "image_size=64",
            "split.val_fraction=0.4"]
    single([*args, "--out", str(tmp_path / "one" / "out")])
    outs = run_array([*args, "--out", str(tmp_path / "three" / "out")])
    assert sum("wrote" in o for o in outs) == 1  # exactly one task merged
    a, b = tree_digest(tmp_path / "one" / "out"), tree_digest(tmp_path / "three" / "out")
    assert "manifest.json" in a and len(a) > 20 and a == b


def test_memory_three_tasks_equal_one(tmp_path):
    logs = write_synthetic_logs(tmp_path / "logs", 10, 20, crash_every=4)
    args = ["build", "memory", "--source", "native", "--input", str(logs), "shard_size=2", "--fewshot",
            "--reflection", "fewshot.key=ego", "split.val_fraction=0.3"]
    single([*args, "--out", str(tmp_path / "one" / "out")])
    outs = run_array([*args, "--out", str(tmp_path / "three" / "out")])
    assert sum("wrote" in o for o in outs) == 1
    a, b = tree_digest(tmp_path / "one" / "out"), tree_digest(tmp_path / "three" / "out")
    assert {"bank.jsonl", "stats.json", "manifest.json", "sft/train.jsonl"} <= a.keys() and a == b


def test_contrastive_three_tasks_equal_one_and_finalize(tmp_path):
    logs = contrastive_logs(tmp_path / "logs")
    args = ["build", "contrastive", "--source", "native", "--input", str(logs), "shard_size=1", "image_size=32",
            "split.val_fraction=0.4"]
    single([*args, "--out", str(tmp_path / "one" / "out")])
    # Tasks 0 and 2 first: nothing is merged yet and --finalize names what is missing.
    out3 = tmp_path / "three" / "out"
    for i in (0, 2):
        p = cli(*args, "--out", str(out3), "--num-tasks", "3", "--task-index", str(i))
        assert "task" in p.communicate(timeout=300)[0] and p.returncode == 0
    assert not (out3 / "manifest.json").exists()
    p = cli(*args, "--out", str(out3), "--finalize")
    msg = p.communicate(timeout=300)[0]
    assert p.returncode == 2 and "shards are not built" in msg and ("train-" in msg or "val-" in msg)
    # Task 1 through the Slurm variables: it finds every shard done and merges.
    p = cli(*args, "--out", str(out3), env={"SLURM_ARRAY_TASK_COUNT": "3", "SLURM_ARRAY_TASK_ID": "1"})
    assert "wrote" in p.communicate(timeout=300)[0] and p.returncode == 0
    a, b = tree_digest(tmp_path / "one" / "out"), tree_digest(out3)
    assert any(k.startswith("images/") for k in a) and a == b
