"""workbench drive end to end on the tiny bundle: in-process and endpoint fast systems, reflection appended
durably and retrieved later, fallbacks for bad answers, resume, kill -9 mid-drive."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from workbench.cli import main
from workbench.runner.durable import DurableLog


def _drive(bundle, out, *extra) -> dict:
    assert main(["drive", "--bundle", str(bundle), "--out", str(out), "--no-progress", *extra]) == 0
    return json.loads((out / "results.json").read_text())


def _steps(out, name):
    return [json.loads(line) for f in sorted((out / "steps" / name).glob("*.jsonl")) for line in open(f)]


@pytest.fixture
def bundle(tiny_bundle_parts, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_parts[0], dst)
    return dst


def test_drive_inprocess_against_baselines(bundle, tmp_path):
    out = tmp_path / "run"
    r = _drive(bundle, out, "--episodes", "2", "--steps", "5", "--configs", "expert,teacher,random,fast_k0,fast_tokens",
               "llm.max_new_tokens=24", "k=3")
    # k=3 is asked for a model trained at k=1 (the tiny bank's few-shot k): allowed, and said in the results
    assert (r["k"], r["trained_k"], r["k_differs_from_training"], r["k_source"]) == (3, 1, True, "drive config")
    assert "trained at k = 1, DIFFERENT" in (out / "report.md").read_text()
    assert list(r["configs"]) == ["expert", "teacher", "random", "fast_k0", "fast_tokens"]
    for c in r["configs"].values():
        assert c["episodes"] == 2 and 0.0 <= c["success_rate"] <= 1.0 and 1 <= c["mean_steps"] <= 5
        assert 0.0 <= c["fallback_rate"] <= 1.0 and c["mean_speed_mps"] > 0
    seeds = {n: [e["seed"] for e in r["episodes"] if e["config"] == n] for n in r["configs"]}
    assert len({tuple(s) for s in seeds.values()}) == 1  # the same seeds for every configuration
    assert r["perception"] == "ground_truth_templates" and r["llm_backend"] == "inprocess"
    fast = _steps(out, "fast_tokens")
    assert all(len(s["retrieved"]) == 3 and s["retrieved"][0]["similarity"] >= s["retrieved"][-1]["similarity"]
               for s in fast)
    assert all(not s["retrieved"] for s in _steps(out, "fast_k0"))
    assert all({"embed", "retrieve", "llm", "perceive", "simulate", "overhead"} <= set(s["latency_ms"]) for s in fast)
    assert all(s["decision"] in ("AC", "DC", "LCL", "LCR", "IDLE", "STOP") for s in fast)
    n_fb = sum(bool(s["fallback"]) for s in fast)  # the 1-epoch tiny model mostly answers garbage: counted
    assert r["configs"]["fast_tokens"]["fallback_rate"] == pytest.approx(n_fb / len(fast), abs=1e-4)
    assert all(s["decision"] == "DC" for s in fast if s["fallback"])
    assert (out / "continual_learning.png").stat().st_size > 0 and (out / "latency.png").stat().st_size > 0
    assert "| fast_tokens |" in (out / "report.md").read_text()
    # Resume: a re-run with the same arguments drives nothing new and reports the same.
    before = (out / "episodes.jsonl").read_text()
    r2 = _drive(bundle, out, "--episodes", "2", "--steps", "5", "--configs", "expert,teacher,random,fast_k0,fast_tokens",
                "llm.max_new_tokens=24", "k=3")
    assert (out / "episodes.jsonl").read_text() == before and r2["configs"] == r["configs"]


def test_first_episode_drives_a_stretch_of_a_larger_run(bundle, tmp_path, capsys):
    # Episodes 1-2 of base seed 7 alone are those episodes of a 3-episode run: same seeds, scenarios and outcomes.
    whole = tmp_path / "whole"
    _drive(bundle, whole, "--episodes", "3", "--steps", "4", "--seed", "7", "--configs", "teacher", "--scenario",
           "highway,merge", "plots=false")
    part = tmp_path / "part"
    _drive(bundle, part, "--episodes", "2", "--steps", "4", "--seed", "7", "--configs", "teacher", "--scenario",
           "highway,merge", "first_episode=1", "plots=false")
    keys = ("index", "seed", "scenario", "steps", "success", "distance_m")

    def rows(out):
        return [{k: r[k] for k in keys} for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())]

    assert rows(part) == rows(whole)[1:] and [r["index"] for r in rows(part)] == [1, 2]
    assert [r["scenario"] for r in rows(part)] == ["merge", "highway"]
    assert main(["drive", "--bundle", str(bundle), "--out", str(tmp_path / "bad"), "--no-progress", "--configs",
                 "teacher", "first_episode=-1"]) != 0
    assert "first_episode >= 0" in capsys.readouterr().err


def test_drive_with_pid_control(bundle, tmp_path, capsys):
    out = tmp_path / "run"
    r = _drive(bundle, out, "--episodes", "2", "--steps", "6", "--configs", "teacher,random", "control=pid",
               "pid.lookahead_s=1.2", "plots=false")
    assert r["control"].startswith("PID") and "PID" in (out / "report.md").read_text()
    for c in r["configs"].values():
        assert c["episodes"] == 2 and c["mean_steps"] >= 1 and c["mean_speed_mps"] > 0
    assert "control: pid" in (out / "config.yaml").read_text()
    # resuming under the other controller is refused, naming the setting
    assert main(["drive", "--bundle", str(bundle), "--out", str(out), "--no-progress", "--episodes", "2", "--steps",
                 "6", "--configs", "teacher,random", "pid.lookahead_s=1.2", "plots=false"]) != 0
    assert "different settings (control)" in capsys.readouterr().err


def test_reflection_appends_durably_and_later_steps_retrieve_it(bundle, tmp_path, chat_server):
    from workbench.runner.bundle import load_bundle

    server = chat_server("ac")  # always accelerate: the ego crashes into slower traffic
    out = tmp_path / "run"
    r = _drive(bundle, out, "--episodes", "4", "--steps", "30", "--configs", "fast_tokens,fast_tokens_reflect",
               "--endpoint", server.url, "plots=false")
    on, off = r["configs"]["fast_tokens_reflect"], r["configs"]["fast_tokens"]
    assert on["collisions"] >= 1 and on["appended_experiences"] >= 1 and off["appended_experiences"] == 0
    assert on["fallback_rate"] == 0.0 and server.requests > 0
    eps = [e for e in r["episodes"] if e["config"] == "fast_tokens_reflect"]
    sizes = [e["bank_size"] for e in eps]
    assert sizes == sorted(sizes) and sizes[-1] > sizes[0]  # the bank grows by what reflection wrote
    written = [i for e in eps for i in (e["reflection"] or {}).get("ids", [])]
    assert all(i.endswith("#reflection") for i in written)
    retrieved = {x["id"] for s in _steps(out, "fast_tokens_reflect") for x in s["retrieved"]}
    assert retrieved & set(written), "no later step retrieved an experience written by reflection"
    assert not any("#reflection" in x["id"] for s in _steps(out, "fast_tokens") for x in s["retrieved"])
    # Durable: a fresh load of the bundle sees every appended experience, with its token.
    b = load_bundle(bundle)
    exps, tokens = b.memory()
    assert [e.id for e in exps[-len(written):]] == written and tokens.shape[0] == len(exps)
    assert all(e.origin == "reflection" and e.decision for e in exps[-len(written):])


@pytest.mark.parametrize("mode,extra,kind", [("garbage", [], "unparseable"), ("oov", [], "unparseable"),
                                             ("slow", ["llm.deadline_s=0.3"], "deadline")])
def test_bad_answers_fall_back_and_are_counted(bundle, tmp_path, chat_server, mode, extra, kind):
    server = chat_server(mode, delay_s=1.0)
    out = tmp_path / "run"
    r = _drive(bundle, out, "--episodes", "1", "--steps", "3", "--configs", "fast_tokens", "--endpoint", server.url,
               "plots=false", *extra)
    steps = _steps(out, "fast_tokens")
    assert r["configs"]["fast_tokens"]["fallback_rate"] == 1.0
    assert all(s["fallback"] == kind and s["decision"] == "DC" for s in steps)


def test_unreachable_endpoint_falls_back(bundle, tmp_path):
    out = tmp_path / "run"
    r = _drive(bundle, out, "--episodes", "1", "--steps", "2", "--configs", "fast_k0", "--endpoint",
               "http://127.0.0.1:9/v1", "plots=false")
    assert r["configs"]["fast_k0"]["fallback_rate"] == 1.0
    assert all(s["fallback"] == "error" for s in _steps(out, "fast_k0"))


def test_kill_9_mid_drive_then_restart(bundle, tmp_path, chat_server):
    """Kill the drive once reflection has appended; the restart completes the run, and the appended log holds
    exactly what an uninterrupted run appends — nothing lost, nothing twice."""
    server = chat_server("ac")
    args = ["--episodes", "3", "--steps", "30", "--configs", "fast_tokens_reflect", "--endpoint", server.url,
            "plots=false"]
    clean = tmp_path / "clean"
    clean_results = _drive(bundle, clean, *args, f"memory_log={tmp_path / 'clean.jsonl'}")
    want = [r["id"] for r in DurableLog(tmp_path / "clean.jsonl").records]
    assert len(want) >= 2
    log = tmp_path / "killed.jsonl"
    out = tmp_path / "run"
    # The child kills itself right after its first append, inside the episode (a deterministic kill point;
    # polling the log from here races with the episode's own record).
    kill_after_first_append = (
        "import os, sys\n"
        "from workbench.runner import durable\n"
        "real = durable.DurableLog.append\n"
        "def append(self, rec):\n"
        "    r = real(self, rec)\n"
        "    if r and self.path.name == 'killed.jsonl':\n"
        "        os.kill(os.getpid(), 9)\n"
        "    return r\n"
        "durable.DurableLog.append = append\n"
        "from workbench.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n")
    cmd = [sys.executable, "-c", kill_after_first_append, "drive", "--bundle", str(bundle), "--out", str(out),
           "--no-progress", *args, f"memory_log={log}"]
    child = subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": os.getcwd()}, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    assert child.wait(timeout=300) == -signal.SIGKILL
    before = [r["id"] for r in DurableLog(log).records]
    assert before, "the drive was killed before reflection appended anything"
    results = _drive(bundle, out, *args, f"memory_log={log}")
    after = [r["id"] for r in DurableLog(log).records]
    assert after[:len(before)] == before
    # the report counts what this drive appended, the killed attempt's records included
    assert (results["configs"]["fast_tokens_reflect"]["appended_experiences"]
            == clean_results["configs"]["fast_tokens_reflect"]["appended_experiences"] == len(want))
    assert [i.replace("drive/run.", "drive/clean.", 1) for i in after] == want  # ids name their run folder
    assert len(Path(log).read_text().splitlines()) == len(want)


def test_d_wording_does_not_depend_on_the_run_folder_or_config(bundle, tmp_path):
    """D's sentence variants are seeded by frame ids: the same seed must read the same in every run and config."""
    args = ("--episodes", "2", "--steps", "4", "--configs", "expert,teacher")
    a, b = tmp_path / "a", tmp_path / "other_name"
    _drive(bundle, a, *args)
    _drive(bundle, b, *args)
    da = [s["description"] for s in _steps(a, "teacher")]
    assert da == [s["description"] for s in _steps(b, "teacher")] and len(da) >= 4
    first = {s["frame"]: s["description"] for s in _steps(a, "expert") if s["step"] == 0}
    assert first == {s["frame"]: s["description"] for s in _steps(a, "teacher") if s["step"] == 0} and len(first) == 2


def test_drive_on_dilus_protocol(bundle, tmp_path):
    out = tmp_path / "dilu"
    r = _drive(bundle, out, "--scenario", "dilu", "--episodes", "1", "--steps", "40", "--configs", "teacher",
               "plots=false")
    (sc,) = r["scenario_configs"]
    assert sc["preset"] == "dilu" and sc["sim"] == {"scenario": "highway", "steps": 30, "policy_hz": 2,
                                                     "vehicles": 15, "lanes": 4, "density": 2.0,
                                                     "hard_brake_prob": 0.0, "speed_changes": False}
    (ep,) = r["episodes"]
    assert ep["scenario"] == "dilu" and ep["steps"] <= 30  # success means 30 decisions without a collision
    assert ep["success"] == (ep["steps"] == 30 and not ep["collisions"]) or ep["end"] == "road_end"
    assert "Scenario dilu: 4 lanes, 15 vehicles, density 2.0" in (out / "report.md").read_text()


def test_reflection_rounds_redrive_failed_seeds_with_the_grown_memory(bundle, tmp_path, chat_server):
    server = chat_server("recall")  # follows a memory of this very scene, else accelerates into traffic
    out = tmp_path / "rounds"
    r = _drive(bundle, out, "--episodes", "3", "--steps", "30", "--configs", "fast_k0,fast_tokens_reflect",
               "--endpoint", server.url, "--rounds", "2", "plots=false")
    rounds = r["rounds"]
    assert [e["round"] for e in rounds] == [0, 1, 2] and {e["config"] for e in rounds} == {"fast_tokens_reflect"}
    r0, r1, r2 = rounds
    seeds = sorted(r["seeds"])
    assert r0["episodes"] == 3 and r0["failed_seeds"] and r0["appended"] >= 1
    assert r1["episodes"] == len(r0["failed_seeds"])  # only the failed seeds are re-driven ...
    assert r2["episodes"] == 3  # ... and every seed in the last round
    assert set(r1["fixed_seeds"]) <= set(r0["failed_seeds"]) and not r1["broken_seeds"]
    assert r1["success_rate"] == round(1 - len(r1["failed_seeds"]) / 3, 4)
    # the configuration summary compares round 0 only; every episode is kept
    assert r["configs"]["fast_tokens_reflect"]["episodes"] == 3
    assert len([e for e in r["episodes"] if e["config"] == "fast_tokens_reflect"]) == 3 + r1["episodes"] + 3
    assert all(e.get("round", 0) == 0 for e in r["episodes"] if e["config"] == "fast_k0")
    # the re-drive retrieves what reflection wrote on that seed, as the exact memory of the scene
    redrive = [json.loads(line) for f in sorted((out / "steps" / "fast_tokens_reflect").glob("r1-*.jsonl"))
               for line in open(f)]
    hits = [x for s in redrive for x in s["retrieved"] if x["id"].endswith("#reflection")]
    assert hits and max(x["similarity"] for x in hits) > 0.99999
    # at the corrected frame it comes first: its token is that frame's query token (a temporal encoder's: the
    # frame and the one before it), not one the base bank's near-identical scenes outrank
    written = [e["id"] for e in map(json.loads, open(bundle / "memory" / "appended.jsonl"))]  # OUT.CONFIG.TASK/FRAME#..
    firsts = []
    for f in sorted((out / "steps" / "fast_tokens_reflect").glob("r1-*.jsonl")):
        task = f.stem.removeprefix("r1-")
        frames = {i.split("/")[-1].split("#")[0] for i in written if f".{task}/" in i}
        firsts += [s["retrieved"][0] for s in map(json.loads, open(f)) if s["frame"].split("/")[-1] in frames]
    assert firsts and all(x["id"].endswith("#reflection") and x["similarity"] > 0.99999 for x in firsts)
    assert any(s["decision"] != "AC" for s in redrive)  # and follows it
    assert "## Reflection rounds" in (out / "report.md").read_text()
    assert set(r0["failed_seeds"]) <= set(seeds)


@pytest.mark.parametrize("fmt", ["gif", "mp4"])
def test_failed_episodes_get_a_video(bundle, tmp_path, chat_server, fmt):
    server = chat_server("ac")  # accelerates into slower traffic: the episodes fail
    out = tmp_path / f"video_{fmt}"
    r = _drive(bundle, out, "--episodes", "2", "--steps", "30", "--configs", "teacher,fast_tokens_reflect",
               "--endpoint", server.url, "video=failed", f"video_format={fmt}", "plots=false")
    failed = [e for e in r["episodes"] if not e["success"]]
    assert failed and all(e["video"] for e in failed)
    assert all(e["video"] is None for e in r["episodes"] if e["success"])  # video=failed
    report = (out / "report.md").read_text()
    for e in failed:
        path = out / e["video"]
        assert path.suffix == f".{fmt}" and f"]({e['video']})" in report
        if fmt == "gif":
            from PIL import Image

            with Image.open(path) as im:
                # one frame per decision at 2 Hz, then the end state, held 1.5 s longer
                assert im.n_frames == e["steps"] + 1 and im.info["duration"] == 500
                im.seek(im.n_frames - 1)
                assert im.info["duration"] == 2000
                assert im.size[0] > im.size[1] / 3  # the BEV and its side panel
        else:
            import cv2

            cap = cv2.VideoCapture(str(path))
            assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == e["steps"] + 4 and cap.get(cv2.CAP_PROP_FPS) == 2
            ok, frame = cap.read()
            cap.release()
            assert ok and frame.std() > 5  # a picture, not a blank frame


def test_memory_ablation_configurations(bundle, tmp_path, chat_server):
    from workbench.runner.agents import MemoryIndex
    from workbench.runner.bundle import load_bundle

    b = load_bundle(bundle)
    full = MemoryIndex(b, "tokens", False)
    small = MemoryIndex(b, "tokens", False, memory_size=5)
    assert len(small) == 5 < len(full) and {e.id for e in small.experiences} <= {e.id for e in full.experiences}
    assert [e.id for e in MemoryIndex(b, "tokens", False, memory_size=5).experiences] == \
        [e.id for e in small.experiences]  # the same subset for every configuration
    rnd = MemoryIndex(b, "random", False)
    token = b.bank.tokens[0]
    got = rnd.query(token, "", 3)
    assert len(got) == 3 and len({(e.source_ref.source, e.source_ref.episode_id) for e, _ in got}) == 3
    b.close()  # it holds the memory log's lock
    server = chat_server("ac")
    r = _drive(bundle, tmp_path / "abl", "--episodes", "1", "--steps", "4", "--configs",
               "fast_random,fast_tokens_m90", "--endpoint", server.url, "plots=false")
    assert set(r["configs"]) == {"fast_random", "fast_tokens_m90"}
    steps = _steps(tmp_path / "abl", "fast_random")
    assert all(len(s["retrieved"]) == r["k"] for s in steps)


def test_lockstep_batch_gives_the_decisions_of_one_by_one(bundle, tmp_path):
    one = _drive(bundle, tmp_path / "one", "--episodes", "3", "--steps", "5", "--configs", "fast_tokens,fast_k0",
                 "plots=false", "llm.max_new_tokens=48")
    many = _drive(bundle, tmp_path / "many", "--episodes", "3", "--steps", "5", "--configs", "fast_tokens,fast_k0",
                  "plots=false", "llm.max_new_tokens=48", "batch=3")
    for name in ("fast_tokens", "fast_k0"):
        a, b = _steps(tmp_path / "one", name), _steps(tmp_path / "many", name)
        assert len(a) == len(b) > 3
        assert [s["decision"] for s in a] == [s["decision"] for s in b]
        assert [s["reasoning"] for s in a] == [s["reasoning"] for s in b]  # greedy: the same text, batched or not
        assert [[x["id"] for x in s["retrieved"]] for s in a] == [[x["id"] for x in s["retrieved"]] for s in b]
        assert one["configs"][name]["success_rate"] == many["configs"][name]["success_rate"]
