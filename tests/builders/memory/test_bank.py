import json
import shutil

import numpy as np
import pytest

from workbench.agent.memory import MemoryBank, experience_dict
from workbench.agent.memory_config import MemoryConfig
from workbench.builders.memory.bank import build_memory
from workbench.config import load_config
from workbench.errors import ConfigError
from workbench.logs.native import write_episode
from workbench.logs.spec import adhoc_spec
from workbench.testing.drive_logs import synthetic_episode, write_synthetic_logs


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return write_synthetic_logs(tmp_path_factory.mktemp("mlogs") / "logs", 8, 30, crash_every=4)


def spec_of(path, *over):
    return adhoc_spec("native", str(path), overrides=list(over) or ["split.val_fraction=0.3"])


def test_build_records_and_round_trip(logs, tmp_path):
    spec = spec_of(logs)
    stats = build_memory(spec, tmp_path / "b", MemoryConfig())
    bank = MemoryBank.load(tmp_path / "b")
    n_frames = sum(len(ep.frames) for ep in spec.reader().iter_episodes())
    assert len(bank) == stats["records"] == n_frames
    e = bank[0]
    assert e.id == f"logs/{e.source_ref.episode_id}/{e.source_ref.frame_index}"
    assert e.split == spec.split_of(e.source_ref.episode_id)
    assert e.decision in ("AC", "DC", "LCL", "LCR", "IDLE", "STOP") and e.reasoning and e.description
    assert e.ego_text.startswith("Your current speed is") and len(e.ego_state) == 9
    assert e.origin == "analytic" and e.extras["decision_source"] == "teacher"
    assert e.teacher["name"] == "analytic" and e.teacher["rule"] and e.teacher["rule_id"]
    # The teacher decides; the expert label is kept as its own field (source labels / trajectory labels).
    from workbench.agent.labels import label_episode
    from workbench.agent.rules import decide_frame

    ep = next(iter(spec.reader().iter_episodes()))
    labels = label_episode(ep.frames)
    mine = [x for x in bank if x.source_ref.episode_id == ep.episode_id]
    assert [x.expert_action for x in mine] == labels
    assert [x.decision for x in mine] == [decide_frame(f).action for f in ep.frames]
    assert all(x.reasoning.endswith(f"({x.decision}).") for x in bank)
    # Accidents: frames within 1 s before a crash are "accident", the rest "ok".
    assert stats["outcomes"]["accident"] > 0 and stats["outcomes"]["ok"] > 0
    crash_t = {e.episode_id: [f.timestamp_us for f in e.frames if f.crashed] for e in spec.reader().iter_episodes()}
    for x in bank:
        t = x.source_ref.timestamp_us
        near = any(0 <= c - t <= 1_000_000 for c in crash_t[x.source_ref.episode_id])
        assert x.outcome == ("accident" if near else "ok"), x.id
    on_disk = json.loads((tmp_path / "b" / "stats.json").read_text())
    timings = json.loads((tmp_path / "b" / "timings.json").read_text())  # kept out of stats.json: not reproducible
    assert on_disk["records"] == len(bank) and timings["build"]["records_per_s"] > 0 and "seconds" not in on_disk["build"]
    assert (tmp_path / "b" / "config.yaml").exists() and (tmp_path / "b" / "README.md").exists()
    assert all(experience_dict(x) == x.to_dict() for x in bank)
    # Save/load round trip is exact.
    bank.save(tmp_path / "copy")
    again = MemoryBank.load(tmp_path / "copy")
    assert [x.to_dict() for x in again] == [x.to_dict() for x in bank]


def test_vlm_description_is_preferred(tmp_path):
    ep = synthetic_episode("vlm", 5)
    ep.frames[2].extras["description"] = "A VLM says: a red car ahead."
    write_episode(ep, tmp_path / "l")
    build_memory(spec_of(tmp_path / "l"), tmp_path / "b", MemoryConfig())
    bank = MemoryBank.load(tmp_path / "b")
    assert bank[2].description == "A VLM says: a red car ahead." and bank[2].extras["description_source"] == "vlm"
    assert bank[1].extras["description_source"] == "template"
    assert "m/s" in bank[1].description and "VLM" not in bank[1].description


def test_teacher_decides_without_expert_labels(logs, tmp_path):
    stats = build_memory(spec_of(logs), tmp_path / "b", load_config(MemoryConfig, {}, ["expert_labels=never", "stride=5"]))
    bank = MemoryBank.load(tmp_path / "b")
    assert all(e.extras["decision_source"] == "teacher" for e in bank)
    assert stats["records"] == len(bank) and len(bank) < 8 * 30 / 4
    assert all(e.expert_action is None for e in bank)


def test_explain_expert_mode_keeps_the_expert_label(logs, tmp_path):
    from workbench.agent.labels import label_episode

    spec = spec_of(logs)
    build_memory(spec, tmp_path / "b", load_config(MemoryConfig, {}, ["teacher_mode=explain_expert"]))
    bank = MemoryBank.load(tmp_path / "b")
    ep = next(iter(spec.reader().iter_episodes()))
    mine = [x for x in bank if x.source_ref.episode_id == ep.episode_id]
    assert [x.decision for x in mine] == [x.expert_action for x in mine] == label_episode(ep.frames)
    assert all(x.extras["decision_source"] == "expert" for x in bank)
    with pytest.raises(ConfigError, match="teacher_mode"):
        load_config(MemoryConfig, {}, ["teacher_mode=copy"]).validate()


def test_parallel_equals_serial_and_resume(logs, tmp_path):
    spec = spec_of(logs)
    build_memory(spec, tmp_path / "w1", MemoryConfig(workers=1, shard_size=2))
    build_memory(spec, tmp_path / "w2", MemoryConfig(workers=2, shard_size=2))
    assert (tmp_path / "w1" / "bank.jsonl").read_bytes() == (tmp_path / "w2" / "bank.jsonl").read_bytes()
    # A finished bank is never replaced silently.
    with pytest.raises(ConfigError, match="finished"):
        build_memory(spec, tmp_path / "w1", MemoryConfig(shard_size=2))
    # Simulate a kill: the bank files (manifest.json, written last, first of all) and one shard are missing;
    # a rerun redoes that shard only.
    out = tmp_path / "w1"
    ref = (out / "bank.jsonl").read_bytes()
    for name in ("manifest.json", "stats.json", "bank.jsonl"):
        (out / name).unlink()
    done = sorted((out / "work" / "shards").glob("*.done"))
    done[0].unlink()
    other = done[1].read_bytes()
    build_memory(spec, out, MemoryConfig(shard_size=2))
    assert (out / "bank.jsonl").read_bytes() == ref and done[1].read_bytes() == other
    # A different config over the same partial build is refused.
    (out / "manifest.json").unlink()
    with pytest.raises(ConfigError, match="other arguments"):
        build_memory(spec, out, MemoryConfig(shard_size=2, stride=3))


def test_tokens_and_hf_dataset(logs, tmp_path):
    build_memory(spec_of(logs), tmp_path / "b", MemoryConfig(stride=10))
    bank = MemoryBank.load(tmp_path / "b")
    tokens = np.arange(len(bank) * 4, dtype=np.float32).reshape(len(bank), 4)
    bank.attach_tokens(tokens)
    bank.save(tmp_path / "b", overwrite=True)
    again = MemoryBank.load(tmp_path / "b")
    assert again.tokens.shape == (len(bank), 4) and [e.token_index for e in again] == list(range(len(bank)))
    ds = again.to_hf_dataset()
    assert len(ds) == len(bank) and ds[1]["token"] == tokens[1].tolist() and ds[0]["decision"] == bank[0].decision
    assert json.loads(ds[0]["teacher"])["name"] == "analytic"
    with pytest.raises(ConfigError):
        bank.attach_tokens(tokens[:-1])


def test_config_validation():
    with pytest.raises(ConfigError, match="teacher"):
        load_config(MemoryConfig, {}, ["teacher=oracle"])
    with pytest.raises(ConfigError, match="import_path"):
        load_config(MemoryConfig, {}, ["teacher=import"])
    with pytest.raises(ConfigError):
        load_config(MemoryConfig, {}, ["policy.max_objects=-1"])
    with pytest.raises(ConfigError):
        build_memory(None, "/tmp/never-written", MemoryConfig())


def test_cli(logs, tmp_path):
    from workbench.cli import main

    shutil.copytree(logs, tmp_path / "logs")
    argv = ["build", "memory", "--source", "native", "--input", str(tmp_path / "logs"), "--out", str(tmp_path / "b"),
            "--fewshot", "--reflection", "fewshot.key=ego", "stride=3", "split.val_fraction=0.5"]
    assert main(argv) == 0
    assert (tmp_path / "b" / "sft" / "train.jsonl").exists() and (tmp_path / "b" / "reflection" / "prompts.jsonl").exists()
    assert main(argv) == 2  # finished: refused without overwrite=true
    assert main(argv + ["overwrite=true", "teacher=nope"]) == 2


def test_bench_command(tmp_path, capsys):
    from workbench.cli import main

    assert main(["bench", "build-memory", "--records", "120", "--workers", "1,2", "--frames-per-episode", "25",
                 "--out", str(tmp_path / "b.json")]) == 0
    res = json.loads((tmp_path / "b.json").read_text())
    assert [r["workers"] for r in res["runs"]] == [1, 2]
    assert all(r["records"] == 120 and r["records_per_s"] > 0 for r in res["runs"])


def test_import_teacher_round_trip(logs, tmp_path):
    from workbench.builders.memory.leapad import export_leapad

    build_memory(spec_of(logs), tmp_path / "b", MemoryConfig(stride=6))
    bank = MemoryBank.load(tmp_path / "b")
    bank.attach_tokens(np.eye(len(bank), 8, dtype=np.float32))
    export_leapad(bank.experiences, bank.tokens, tmp_path / "lp" / "mem.json", tmp_path / "lp" / "mem.npy")
    cfg = load_config(MemoryConfig, {}, ["teacher=import", f"import_path={tmp_path / 'lp'}", "fewshot.enabled=true",
                                          "fewshot.k=2"])
    stats = build_memory(None, tmp_path / "imp", cfg)
    imported = MemoryBank.load(tmp_path / "imp")
    assert len(imported) == len(bank) and imported.tokens.shape == (len(bank), 8)
    assert [e.decision for e in imported] == [e.decision for e in bank] and stats["origins"] == {"import": len(bank)}
    assert stats["fewshot"]["examples"] == {"train": len(bank)}  # tokens attached: key=auto retrieves by them


def test_export_leapad_layout_round_trips(logs, tmp_path):
    from workbench.builders.memory.leapad import import_leapad

    stats = build_memory(spec_of(logs), tmp_path / "b", MemoryConfig(export_leapad=True))
    ex = stats["leapad_export"]
    assert ex["dim"] == 384 and "text embeddings" in ex["embedding"]
    bank = MemoryBank.load(tmp_path / "b")
    back, emb = import_leapad(tmp_path / "b" / "leapad" / "memory.json", tmp_path / "b" / "leapad" / "memory.npy")
    kept = [e for e in bank if e.decision is not None]
    assert len(back) == ex["records"] == len(kept) and emb.shape == (len(kept), 384)
    assert [e.decision for e in back] == [e.decision for e in kept]
    # Rows are unit-norm embeddings of each record's own description: identical texts, identical rows.
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-4)
    same = [i for i in range(1, len(kept)) if kept[i].description == kept[0].description]
    if same:
        np.testing.assert_allclose(emb[same[0]], emb[0], atol=1e-6)


def test_bench_command_times_the_fewshot_step(tmp_path):
    from workbench.cli import main

    assert main(["bench", "build-memory", "--records", "60", "--workers", "1", "--frames-per-episode", "20",
                 "--fewshot", "ego", "--out", str(tmp_path / "b.json")]) == 0
    run = json.loads((tmp_path / "b.json").read_text())["runs"][0]
    assert run["fewshot_key"] == "ego" and run["fewshot_s"] >= 0 and run["sft_examples"] > 0
    assert 0 < run["distinct_descriptions"] <= 60


def test_fingerprint_ignores_post_processing_options():
    from workbench.builders.memory.bank import _fingerprint
    from workbench.logs.spec import adhoc_spec

    spec = adhoc_spec("native", "/nonexistent")
    base = _fingerprint(MemoryConfig(), [spec])
    # Resuming a killed build with another post-processing step or worker count re-uses its shards ...
    assert _fingerprint(load_config(MemoryConfig, {}, ["export_leapad=true", "workers=2", "fewshot.enabled=true"]),
                        [spec]) == base
    # ... but anything that changes the rows does not.
    assert _fingerprint(MemoryConfig(stride=2), [spec]) != base


def test_leapad_export_carries_speed_and_steer_of_the_frame(logs, tmp_path):
    import dataclasses

    from workbench.builders.memory.leapad import export_leapad, import_leapad
    from workbench.logs.native import read_episode_dir

    build_memory(spec_of(logs), tmp_path / "b", MemoryConfig())
    bank = MemoryBank.load(tmp_path / "b")
    e = next(x for x in bank if abs(x.extras["steer"]) > 1e-3)
    frame = read_episode_dir(logs / e.source_ref.episode_id).frames[e.source_ref.frame_index]
    assert e.extras["steer"] == pytest.approx(frame.controls.steer, abs=1e-6)
    exps = [dataclasses.replace(x, token_index=i) for i, x in enumerate(bank)]
    export_leapad(exps, np.ones((len(exps), 4), np.float32), tmp_path / "m.json", tmp_path / "m.npy")
    back, _ = import_leapad(tmp_path / "m.json", tmp_path / "m.npy")
    b = back[[x.id for x in bank if x.decision is not None].index(e.id)]
    assert b.extras["leapad"]["steer"] == pytest.approx(e.extras["steer"], abs=0.005)  # LeapAD prints 2 decimals
    assert b.extras["leapad"]["speed_mps"] == pytest.approx(frame.ego.speed, abs=0.05)


def test_cli_mix_joins_specs(logs, tmp_path):
    from pathlib import Path

    from workbench.cli import main

    carla = Path(__file__).resolve().parents[3] / "datasets" / "carla-tiny.yaml"
    assert main(["build", "memory", "--source", "native", "--input", str(logs), "--mix", str(carla),
                 "--out", str(tmp_path / "b"), "split.val_fraction=0.3"]) == 0
    bank = MemoryBank.load(tmp_path / "b")
    by_source = {}
    for e in bank:
        by_source[e.id.split("/")[0]] = by_source.get(e.id.split("/")[0], 0) + 1
    n_logs = sum(len(ep.frames) for ep in spec_of(logs).reader().iter_episodes())
    assert by_source == {"logs": n_logs, "carla-tiny": 30}


def test_teacher_belongs_to_the_processor_not_the_process():
    import pickle

    from workbench.agent.teachers import AnalyticTeacher, AnalyticTeacherConfig
    from workbench.builders.memory.bank import EpisodeProcessor

    a = EpisodeProcessor(MemoryConfig(analytic=AnalyticTeacherConfig(min_gap_m=3.0)))
    b = EpisodeProcessor(MemoryConfig())
    assert isinstance(a.teacher, AnalyticTeacher) and a.teacher is a.teacher
    assert a.teacher is not b.teacher and (a.teacher.cfg.min_gap_m, b.teacher.cfg.min_gap_m) == (3.0, 5.0)
    copy = pickle.loads(pickle.dumps(a))  # what a worker process receives
    assert copy._teacher is None and copy.teacher.cfg.min_gap_m == 3.0
    import workbench.builders.memory.bank as bank_module

    assert not hasattr(bank_module, "_TEACHERS")
    out = a(("episode", synthetic_episode("ep", 5), None, "d", "train"))
    assert out.counters["experiences"] == 5

