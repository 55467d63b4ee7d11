"""reflection=llm: the slow system behind a real OpenAI-compatible server on 127.0.0.1 gets the memory builder's
reflection prompt; its answer becomes corrected experiences appended durably; a bad answer or an unreachable
endpoint is counted and falls back (analytic, or nothing), never a crash."""

from __future__ import annotations

import json
import shutil

import pytest

from workbench.agent.reflection import REFLECTION_SYSTEM_PROMPT
from workbench.cli import main
from workbench.runner.slow import parse_reflection

QUEUE = [{"id": f"drive/e/{i}", "frame_index": i, "seconds_before": float(s), "decision": "AC",
          "description": f"D{i}", "ego_text": "E"} for i, s in ((2, 3), (4, 2), (6, 1))]


def _block(t: str, decision: str, why: str = "A car ahead is slow.") -> str:
    return f"### t-{t}s\n## Reasoning\n{why}\n## Decision\n{decision}"


def test_parse_reflection_matches_blocks_to_queued_decisions():
    text = "\n\n".join([_block("3", "DC"), _block("2", "AC"), _block("1", "STOP", "Stop now."),
                        _block("7", "DC"), _block("1.2", "FLY")])
    ans = parse_reflection("Here is my analysis.\n" + text, QUEUE, period_s=1.0)
    assert ans.failure is None and ans.unchanged == 1  # t-2s repeats AC: no correction
    assert [(e["frame_index"], d, r) for e, d, r in ans.corrections] == [(2, "DC", "A car ahead is slow."),
                                                                         (6, "STOP", "Stop now.")]
    assert len(ans.rejected) == 2 and ans.rejected[0].startswith("t-7s: no queued decision")
    assert "FLY" in ans.rejected[1] or "t-1.2s" in ans.rejected[1]


@pytest.mark.parametrize("text,failure", [("I cannot tell.", "unparseable"), (_block("9", "DC"), "unparseable"),
                                          (_block("3", "JUMP"), "unparseable"), ("", "unparseable"),
                                          ("No decision needs correcting.", None)])
def test_parse_reflection_failures(text, failure):
    ans = parse_reflection(text, QUEUE)
    assert ans.failure == failure and ans.corrections == []


def _drive(bundle, out, *extra) -> dict:
    assert main(["drive", "--bundle", str(bundle), "--out", str(out), "--no-progress", "--episodes", "3",
                 "--steps", "30", "--configs", "fast_tokens_reflect", "plots=false", *extra]) == 0
    return json.loads((out / "results.json").read_text())


def _appended(path) -> list[dict]:
    return [json.loads(line) for line in open(path)] if path.exists() else []


@pytest.fixture
def bundle(tiny_bundle_parts, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_parts[0], dst)
    return dst


def test_llm_reflection_writes_the_endpoints_corrections(bundle, tmp_path, chat_server):
    server = chat_server("ac", reflect="mixed")  # the fast system accelerates into traffic; reflection says STOP
    log = tmp_path / "appended.jsonl"
    r = _drive(bundle, tmp_path / "run", "--endpoint", server.url, "reflection=llm",
               f"reflection_llm.base_url={server.url}", "reflection_llm.model=slow-test", f"memory_log={log}")
    c = r["configs"]["fast_tokens_reflect"]
    assert r["reflection"] == "llm" and c["collisions"] >= 1 and c["reflections"] == c["collisions"]
    assert len(server.reflections) == c["reflections"] and c["reflection_llm_failures"] == {}
    sent = server.reflections[0]
    assert sent[0]["content"] == REFLECTION_SYSTEM_PROMPT and "### t-1s" in sent[1]["content"]
    recs = _appended(log)
    assert c["appended_experiences"] == len(recs) >= 1
    for rec in recs:
        e = rec["experience"]
        assert e["id"].endswith("#reflection") and e["decision"] == "STOP" and e["origin"] == "reflection"
        assert e["teacher"] == {"name": "llm", "model": "slow-test"} and e["reasoning"].startswith("Reflection: a vehicle")
        assert e["extras"]["original_decision"] == "AC" and len(rec["token"]) > 0
    refl = [e["reflection"] for e in r["episodes"] if e["reflection"]]
    assert all(x["slow"] == "llm" and x["llm_rejected"] == 2 for x in refl)  # t-99s and the FLY block
    assert sum(x["llm_corrections"] for x in refl) >= len(recs)  # ids already in the log are not appended twice


@pytest.mark.parametrize("reflect,extra,kind,slow", [
    ("garbage", [], "unparseable", "analytic (llm unparseable)"),
    ("garbage", ["reflection_llm.on_failure=skip"], "unparseable", "none (llm unparseable)"),
    (None, [], "error", "analytic (llm error)")])
def test_bad_or_unreachable_reflection_endpoint_is_counted_and_falls_back(bundle, tmp_path, chat_server, reflect,
                                                                          extra, kind, slow):
    server = chat_server("ac", reflect=reflect or "stop")
    url = server.url if reflect else "http://127.0.0.1:9/v1"  # nothing listens on the discard port
    log = tmp_path / "appended.jsonl"
    r = _drive(bundle, tmp_path / "run", "--endpoint", server.url, "reflection=llm",
               f"reflection_llm.base_url={url}", "reflection_llm.max_retries=0", f"memory_log={log}", *extra)
    c = r["configs"]["fast_tokens_reflect"]
    assert c["collisions"] >= 1 and c["reflection_llm_failures"] == {kind: c["reflections"]}
    assert all(e["reflection"]["slow"] == slow for e in r["episodes"] if e["reflection"])
    recs = _appended(log)
    if slow.startswith("none"):  # on_failure=skip
        assert recs == [] and c["appended_experiences"] == 0
    else:  # the analytic slow system's corrections instead
        assert recs and all(x["experience"]["teacher"]["name"] == "analytic" for x in recs)
    assert "Reflection endpoint failures" in (tmp_path / "run" / "report.md").read_text()


class _Bank:
    """What reflect() needs of a bundle: an embedder and a durable append."""

    def __init__(self):
        self.appended = []
        self.embedder = self

    def embed_many(self, views, ego, prev_views=None, prev_ego=None):
        import numpy as np

        return np.zeros((len(views), 4), np.float32)

    def append(self, e, tok, written_by):
        self.appended.append(e)
        return True


def _crashed_live_episode():
    """A random-policy highway episode driven as the runner drives it (seed 1's first episode crashes)."""
    from workbench.runner.reflect import FrameQueue
    from workbench.sim.env import ClosedLoopEnv
    from workbench.sim.highway import SimConfig
    from workbench.sim.policies import RandomPolicy
    from workbench.sim.recorder import episode_seed

    seed = episode_seed(1, 0)
    env = ClosedLoopEnv(config=SimConfig(steps=16, vehicles=30))
    policy = RandomPolicy()
    policy.reset(seed)
    obs = env.reset(seed, episode_id="drive-highway-test")
    queue = FrameQueue(10, 1.0, 2)
    for i in range(16):
        d = policy(i, obs.frame)
        queue.push(obs.frame, obs.image, d, None, f"D{i}")
        obs, ev = env.step(d)
        if ev.done:
            break
    assert ev.collision
    queue.push(obs.frame, obs.image, "IDLE", None, "")
    return env, queue, seed


def test_runner_reflection_is_proven_by_replaying_the_live_env():
    from workbench.agent.memory_config import MemoryConfig
    from workbench.runner.reflect import make_verifier, reflect

    env, queue, seed = _crashed_live_episode()
    with env:
        v = make_verifier(env, queue, seed, MemoryConfig().reflection)
        assert v.reproduced and v.baseline["crash_index"] == queue.frames[-1][0].index
        bank = _Bank()
        r = reflect(bank, queue, "run.fast.0000", "highway", MemoryConfig(), 10, 1.0, {"seed": seed}, env=env)
        counts = r["verification"]
        assert r["accident"] and r["replays"] > 1 and counts["not_verifiable"] == 0
        assert counts["verified"] == len(bank.appended) == r["appended"]
        assert counts["unverified_written"] == 0
        for e in bank.appended:  # each written correction carries the replay that proves it
            rp = e.extras["replay"]
            assert e.extras["verified"] and rp["collided"] is False and rp["control"]["collided"] is True
            assert rp["frame_index"] == e.source_ref.frame_index and rp["decision"] == e.decision
            assert v(rp["frame_index"], e.decision)["collided"] is False  # the same answer replayed again
        # Without the env nothing can be replayed: the physics-checked corrections are counted as unverified.
        r = reflect(_Bank(), queue, "run.fast.0000", "highway", MemoryConfig(), 10, 1.0, {"seed": seed})
        assert r["verification"]["unverified_written"] == r["corrected"] and "replays" not in r
