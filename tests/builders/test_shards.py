"""The generic sharded writer: deterministic shard plan, resume, fingerprints, bad items, workers."""

from __future__ import annotations

import json

import pytest

from workbench.builders.shards import ItemOutput, WorkItem, plan_shards, run_shards
from workbench.errors import ConfigError, LogError


def square(x: int) -> ItemOutput:
    if x == 13:
        raise LogError("unlucky record", file="numbers.txt", record=x)
    return ItemOutput([{"x": x, "y": x * x}], {"rows": 1, "odd": x % 2})


def items(n: int = 20) -> list[WorkItem]:
    return [WorkItem(f"n{i:03d}", "val" if i % 5 == 0 else "train", i) for i in range(n)]


def test_plan_is_deterministic():
    shards = plan_shards(items(), 4)
    assert [s.name for s in shards] == ["val-00000", "train-00000", "train-00001", "train-00002", "train-00003"]  # first-seen split order
    assert [i.item_id for i in shards[1].items] == ["n001", "n002", "n003", "n004"]
    with pytest.raises(ConfigError, match="duplicate"):
        plan_shards(items() + [WorkItem("n001", "train", 1)], 4)


def test_run_resume_and_errors(tmp_path):
    import pyarrow as pa

    schema = pa.schema([("x", pa.int64()), ("y", pa.int64())])
    its = [i for i in items() if i.payload != 13]
    a, b = tmp_path / "a", tmp_path / "b"
    man = run_shards(a, its, square, fingerprint="f1", shard_size=3, schema=schema, progress=False)
    assert man["splits"] == {"train": 15, "val": 4} and man["counters"]["rows"] == 19
    assert [json.loads(x)["x"] for x in (a / "val.jsonl").read_text().splitlines()] == [0, 5, 10, 15]
    run_shards(b, its, square, fingerprint="f1", shard_size=3, schema=schema, workers=2, progress=False)
    for name in ("train.jsonl", "val.jsonl", "shards/index.json", "data/train-00002.parquet"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    # Resume: a finished shard whose files match its marker is not recomputed, a missing one is.
    (b / "shards" / "train-00001.done").unlink()
    kept = (b / "shards" / "train-00000.done").stat().st_mtime_ns
    run_shards(b, its, square, fingerprint="f1", shard_size=3, schema=schema, progress=False)
    assert (b / "shards" / "train-00000.done").stat().st_mtime_ns == kept
    assert (b / "shards" / "train-00001.done").exists()
    assert (b / "train.jsonl").read_bytes() == (a / "train.jsonl").read_bytes()
    with pytest.raises(ConfigError, match="other arguments"):
        run_shards(b, its, square, fingerprint="f2", shard_size=3, progress=False)
    # A bad item stops the run naming it, or is counted with skip_bad.
    with pytest.raises(LogError, match=r"n013.*unlucky record"):
        run_shards(tmp_path / "c", items(), square, fingerprint="f1", shard_size=3, progress=False)
    man = run_shards(tmp_path / "d", items(), square, fingerprint="f1", shard_size=3, skip_bad=True, workers=2,
                     progress=False)
    assert [x["item"] for x in man["bad"]] == ["n013"] and man["splits"]["train"] == 15


def test_a_damaged_shard_is_rebuilt_not_merged_short(tmp_path, caplog):
    items = [WorkItem(f"i{k}", "train", k) for k in range(10)]

    def process(k):
        return ItemOutput([{"id": k, "v": k * k}])

    out = tmp_path / "b"
    run_shards(out, items, process, fingerprint="fp", shard_size=5)
    whole = (out / "train.jsonl").read_bytes()
    shard = sorted((out / "shards").glob("*.jsonl"))[0]
    shard.write_bytes(b"".join(shard.read_bytes().splitlines(keepends=True)[:2]))  # 3 of its 5 rows lost
    (out / "train.jsonl").unlink()
    (out / "shards" / "index.json").unlink()
    run_shards(out, items, process, fingerprint="fp", shard_size=5)
    assert (out / "train.jsonl").read_bytes() == whole  # all 10 rows, not 7
    assert "damaged or incomplete" in caplog.text
