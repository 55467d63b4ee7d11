"""Built datasets travel: manifest.json, relocation without the source logs, the typed loader and its refusals."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from workbench import __version__
from workbench.agent.memory_config import MemoryConfig
from workbench.builders.contrastive import ContrastiveConfig, build_contrastive
from workbench.builders.instruct import InstructConfig, build_instruct
from workbench.builders.manifest import PROMPT_VERSION, file_table
from workbench.builders.memory.bank import build_memory
from workbench.config import load_config
from workbench.data import (
    ContrastiveDataset,
    ContrastiveRow,
    InstructDataset,
    MemoryDataset,
    load_dataset_dir,
)
from workbench.errors import LogError
from workbench.logs.native import write_episode
from workbench.logs.schema import Camera
from workbench.logs.spec import adhoc_spec
from workbench.testing.camera_logs import make_synthetic_log
from workbench.testing.drive_logs import synthetic_episode, write_synthetic_logs


def contrastive_logs(root: Path, n: int = 4, size: tuple[int, int] = (64, 36)) -> Path:
    w, h = size
    rng = np.random.default_rng(1)
    for e in range(n):
        ep = synthetic_episode(f"ep{e:03d}", 8, seed=e, lane_change=e % 2 == 1)
        images = {}
        for f in ep.frames:
            f.cameras = {"CAM_FRONT": Camera("CAM_FRONT", "x.png", w, h)}
            images[f.index] = {"CAM_FRONT": rng.integers(0, 255, (h, w, 3), dtype=np.uint8)}
        write_episode(ep, root, images=images)
    return root


def move_away(out: Path, tmp_path: Path, *sources: Path) -> Path:
    """Move a built folder elsewhere and delete its source logs."""
    dest = tmp_path / "elsewhere" / "moved"
    dest.parent.mkdir()
    shutil.move(str(out), str(dest))
    for s in sources:
        shutil.rmtree(s)
    return dest


def test_contrastive_moves_without_its_logs(tmp_path):
    logs = contrastive_logs(tmp_path / "logs")
    spec = adhoc_spec("native", str(logs), overrides=["split.mode=lists", "split.train=[ep000, ep001]",
                                                      "split.val=[ep002, ep003]"])
    cfg = load_config(ContrastiveConfig, {}, ["image_size=48", "resize_mode=longest", "image_ext=.png"])
    build_contrastive([spec], tmp_path / "c", cfg, progress=False)
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["builder"] == "contrastive" and manifest["workbench_version"] == __version__
    assert manifest["prompt_version"] == PROMPT_VERSION and manifest["config"]["image_size"] == 48
    assert manifest["sources"][0]["input"] == str(logs) and manifest["info"]["images"] == "copy"
    assert manifest["files"] == file_table(tmp_path / "c")  # every file but the manifest, build state excluded
    assert not any(k.startswith("work/") for k in manifest["files"])
    moved = move_away(tmp_path / "c", tmp_path, logs)
    ds = load_dataset_dir(moved, verify_hashes=True)
    assert isinstance(ds, ContrastiveDataset) and sorted(ds.splits) == ["train", "val"]
    assert sum(ds.counts.values()) == 4 * 8
    for split in ds.splits:
        rows = ds.rows(split)
        assert len(rows) == ds.counts[split] and isinstance(rows[0], ContrastiveRow)
        for r in rows:
            assert r.split == split and len(r.ego_state) == 9 and r.images[0].startswith(str(moved))
            img = cv2.imread(r.images[0])
            assert img is not None and img.shape == (27, 48, 3)  # 64x36 with the longest side at 48, aspect kept
        a = ds.arrays(split)
        assert a["ego_state"].shape == (len(rows), 9) and a["steer"].dtype == np.float32
        assert a["brake_on"].tolist() == [r.brake_on for r in rows] and a["images"].shape == (len(rows), 1)
        assert ds.hf(split)["images"][0] == list(rows[0].images)


def test_contrastive_reference_mode_records_the_root(tmp_path):
    logs = contrastive_logs(tmp_path / "logs", n=2)
    spec = adhoc_spec("native", str(logs), overrides=["name=sim", "split.val_fraction=0.0"])
    build_contrastive([spec], tmp_path / "c", ContrastiveConfig(images="reference"), progress=False)
    m = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert m["info"]["images"] == "reference" and m["info"]["image_roots"] == {"sim": str(logs.resolve())}
    assert not (tmp_path / "c" / "images").exists()
    raw = (tmp_path / "c" / "train.parquet")
    import pyarrow.parquet as pq

    assert pq.read_table(raw).column("images")[0].as_py() == ["ep000/images/CAM_FRONT/000000.png"]  # relative
    # The source logs move: the recorded root is gone, a new one is given.
    shutil.move(str(logs), str(tmp_path / "logs2"))
    with pytest.raises(LogError, match=r"image root of dataset 'sim' is gone.*image_roots"):
        load_dataset_dir(tmp_path / "c")
    ds = load_dataset_dir(tmp_path / "c", image_roots={"sim": str(tmp_path / "logs2")})
    assert all(cv2.imread(r.images[0]) is not None for r in ds.rows("train"))


def test_instruct_moves_without_its_logs(tmp_path):
    logs = make_synthetic_log(tmp_path / "logs", n_episodes=3, n_frames=3, width=160, height=90)
    spec = adhoc_spec("native", str(logs), overrides=["split.mode=lists", "split.train=[ep000, ep001]",
                                                      "split.val=[ep002]"])
    build_instruct(spec, tmp_path / "i", InstructConfig(image_size=64), progress=False)
    moved = move_away(tmp_path / "i", tmp_path, logs)
    ds = load_dataset_dir(moved, verify_hashes=True)
    assert isinstance(ds, InstructDataset) and ds.counts == {"train": 6, "val": 3}
    for split in ds.splits:
        rows = list(ds.rows(split))
        assert len(rows) == ds.counts[split]
        for r in rows:
            # 160x90 at 64 px is below Qwen2.5-VL's min_pixels: written at the size its processor feeds, 84x56
            assert all(cv2.imread(p).shape == (56, 84, 3) for p in r["images"])
    assert ds.hf("val")[0]["images"][0].size == (84, 56)


def test_memory_moves_and_loads(tmp_path):
    logs = write_synthetic_logs(tmp_path / "logs", 4, 10, crash_every=2)
    spec = adhoc_spec("native", str(logs), overrides=["split.mode=lists", "split.train=[ep00000, ep00001]",
                                                      "split.val=[ep00002, ep00003]"])
    frames = sum(len(ep.frames) for ep in spec.reader().iter_episodes())
    build_memory(spec, tmp_path / "m",
                 load_config(MemoryConfig, {}, ["fewshot.enabled=true", "fewshot.key=ego"]))
    m = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert m["builder"] == "memory" and "timings.json" not in m["files"] and "bank.jsonl" in m["files"]
    assert m["info"]["sft"] and sum(m["counts"].values()) == frames and len(m["counts"]) == 2
    moved = move_away(tmp_path / "m", tmp_path, logs)
    ds = load_dataset_dir(moved, verify_hashes=True)
    assert isinstance(ds, MemoryDataset) and len(ds.bank()) == frames and (ds.sft_dir / "train.jsonl").exists()


def test_rejects_what_is_not_a_built_dataset(tmp_path):
    with pytest.raises(LogError, match="no such dataset folder"):
        load_dataset_dir(tmp_path / "nope")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "train.jsonl").write_text("{}\n")
    with pytest.raises(LogError, match=r"manifest.json: not a built dataset: manifest.json is missing.*train.jsonl"):
        load_dataset_dir(tmp_path / "plain")
    (tmp_path / "plain" / "shards").mkdir()
    with pytest.raises(LogError, match="unfinished build.*--finalize"):
        load_dataset_dir(tmp_path / "plain")
    logs = contrastive_logs(tmp_path / "logs", n=2)
    out = tmp_path / "c"
    build_contrastive([adhoc_spec("native", str(logs))], out, ContrastiveConfig(image_size=16), progress=False)
    image = next(k for k in json.loads((out / "manifest.json").read_text())["files"] if k.startswith("images/"))
    data = (out / image).read_bytes()
    (out / image).write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # same size, other bytes
    load_dataset_dir(out)  # sizes match: only the hash check sees it
    with pytest.raises(LogError, match=rf"changed since the build.*{image}"):
        load_dataset_dir(out, verify_hashes=True)
    (out / image).unlink()
    with pytest.raises(LogError, match=rf"1 file\(s\) listed in manifest.json are missing: {image}"):
        load_dataset_dir(out)
    m = json.loads((out / "manifest.json").read_text())
    del m["counts"], m["builder"]
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(LogError, match=r"missing key\(s\) \['builder', 'counts'\]"):
        load_dataset_dir(out)
