"""The simulator-code fingerprint: stable for the same code, a recorded one that differs is named (module,
highway-env version or digest), and the collector records it beside collect_config.yaml."""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import logging
import shutil

from workbench.config import load_config
from workbench.sim import fingerprint as fp
from workbench.sim.fingerprint import (
    FINGERPRINT_FILE,
    MODULES,
    fingerprint_mismatch,
    recorded_fingerprint,
    sim_fingerprint,
)
from workbench.sim.recorder import CollectConfig, collect


def test_same_code_same_fingerprint_and_no_mismatch():
    a, b = sim_fingerprint(), sim_fingerprint()
    assert a == b
    assert sorted(a["modules"]) == sorted(f"{m}.py" for m in MODULES)
    src = (fp._SIM_DIR / "highway.py").read_bytes()
    assert a["modules"]["highway.py"] == hashlib.sha256(src).hexdigest()
    assert a["highway_env"] == importlib.metadata.version("highway-env")
    assert len(a["sha256"]) == 64 and a["sha256"] != a["modules"]["highway.py"]
    assert fingerprint_mismatch(a) is None
    assert fingerprint_mismatch(json.loads(json.dumps(a))) is None  # as read back from the JSON file


def test_a_recorded_difference_is_named():
    rec = sim_fingerprint()
    rec["modules"]["policies.py"] = "0" * 64
    assert fingerprint_mismatch(rec) == ("the collection was recorded with other simulator code "
                                         "(policies.py differs)")
    rec["modules"]["ego.py"] = "1" * 64
    rec["highway_env"] = "0.0.1"
    now = importlib.metadata.version("highway-env")
    assert fingerprint_mismatch(rec) == ("the collection was recorded with other simulator code "
                                         f"(ego.py, policies.py differ; highway-env 0.0.1 then, {now} now)")
    only_digest = {**sim_fingerprint(), "sha256": "ab" * 32}
    assert fingerprint_mismatch(only_digest) == ("the collection was recorded with other simulator code "
                                                 f"(fingerprint abababababab then, {sim_fingerprint()['sha256'][:12]} now)")


def test_an_edited_module_changes_its_hash_only(tmp_path, monkeypatch):
    before = sim_fingerprint()
    copy = tmp_path / "sim"
    shutil.copytree(fp._SIM_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "highway_paths.py").write_bytes((copy / "highway_paths.py").read_bytes() + b"\n# edited\n")
    monkeypatch.setattr(fp, "_SIM_DIR", copy)
    after = sim_fingerprint()
    assert [k for k in after["modules"] if after["modules"][k] != before["modules"][k]] == ["highway_paths.py"]
    assert after["sha256"] != before["sha256"]
    assert fingerprint_mismatch(before) == ("the collection was recorded with other simulator code "
                                            "(highway_paths.py differs)")


def test_nothing_recorded_is_no_mismatch_and_garbage_is_named(tmp_path):
    # None: a collection made before fingerprints were recorded, or a hand-made native log.
    assert fingerprint_mismatch(None) is None
    assert recorded_fingerprint(tmp_path) is None
    assert "unreadable" in fingerprint_mismatch({})
    (tmp_path / FINGERPRINT_FILE).write_text("{torn")
    assert recorded_fingerprint(tmp_path) == {}
    assert fingerprint_mismatch(recorded_fingerprint(tmp_path)) == (
        "the collection's simulator fingerprint is unreadable, so its simulator code is unknown")


def test_collect_records_it_and_a_resume_keeps_the_first(tmp_path, caplog):
    cfg = load_config(CollectConfig, None, ["episodes=1", "sim.steps=3"])
    out = tmp_path / "c"
    collect(cfg, out, progress=False)
    written = json.loads((out / FINGERPRINT_FILE).read_text())
    assert written == sim_fingerprint()
    ep_dir = next(p for p in out.iterdir() if p.is_dir())
    assert recorded_fingerprint(ep_dir) == written  # found beside an episode, as collect_config.yaml is
    # Recorded by other code: a resume keeps that record (it describes the episodes there) and warns.
    other = {**written, "modules": {**written["modules"], "highway.py": "0" * 64}}
    (out / FINGERPRINT_FILE).write_text(json.dumps(other))
    with caplog.at_level(logging.WARNING, logger="workbench.sim.recorder"):
        collect(load_config(CollectConfig, None, ["episodes=2", "sim.steps=3"]), out, progress=False)
    assert json.loads((out / FINGERPRINT_FILE).read_text()) == other
    assert "resuming under other simulator code" in caplog.text and "highway.py differs" in caplog.text
