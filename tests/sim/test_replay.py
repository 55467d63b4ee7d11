"""Counterfactual replay: a plain replay of a collected episode reproduces its log pose for pose and its crash
frame exactly; a changed decision changes the outcome; a log the replay cannot reproduce says so."""

from __future__ import annotations

import dataclasses

import pytest

from workbench.logs.native import finished_episode_dirs, read_episode_dir
from workbench.sim.highway import SimConfig
from workbench.sim.recorder import CollectConfig, collect
from workbench.sim.replay import replay, source_from_episode, verifier_for_episode, why_not_replayable

SIM = SimConfig(steps=16, vehicles=30)


def _collected(tmp_path, policy: str, seed: int):
    out = tmp_path / f"{policy}{seed}"
    collect(CollectConfig(scenarios=["highway"], episodes=1, seed=seed, policy=policy, sim=SIM), out, progress=False)
    d = finished_episode_dirs(out)[0]
    return read_episode_dir(d), d


@pytest.fixture(scope="module")
def crashed(tmp_path_factory):
    """A random-policy highway episode that crashes (seed 1: at frame 9); random decisions do not depend on
    the teacher, which other work changes."""
    ep, d = _collected(tmp_path_factory.mktemp("replay"), "random", 1)
    assert ep.extras["end"] == "crashed"
    return ep, d


def test_plain_replay_reproduces_the_logged_crash_frame_and_every_pose(crashed):
    ep, d = crashed
    crash = next(f.index for f in ep.frames if f.crashed)
    v, why = verifier_for_episode(ep, d)
    assert why is None
    with v:
        assert v.reproduced, v.baseline
        assert v.baseline["crash_index"] == crash and v.baseline["collided"] and v.baseline["diverged_at"] is None
        assert v.baseline["frames"] == crash and v.watch is not None  # the gap is measured to what was hit
        # The logged decision at a frame, asked for explicitly, is the plain replay (held, it may differ).
        assert v(0, None)["collided"] == v(0, ep.frames[0].extras["decision"])["collided"]


def test_plain_replay_of_a_teacher_episode_is_exact(tmp_path):
    ep, d = _collected(tmp_path, "teacher", 5)
    src = source_from_episode(ep, dataclasses.replace(SIM, scenario="highway"))
    out = replay(src, margin_s=0.0)
    crash = next((f.index for f in ep.frames if f.crashed), None)
    assert out.error is None and out.diverged_at is None
    assert out.crash_index == crash and out.collided == (crash is not None)
    if crash is None:  # the teacher drove the whole episode: the replay ends where the log does
        assert out.frames == len(ep.frames)


def test_a_changed_decision_changes_the_outcome(crashed):
    ep, d = crashed
    crash = next(f.index for f in ep.frames if f.crashed)
    v, _ = verifier_for_episode(ep, d, then="hold", margin_s=2.0)
    with v:
        outcomes = {j: v(j, "STOP") for j in range(crash)}
        avoided = [j for j, o in outcomes.items() if not o["collided"]]
        assert avoided, "stopping early in a random episode avoids its crash"
        o = outcomes[avoided[0]]
        # simulated past the crash time by the margin (2 s = 4 frames), with a positive least gap
        assert o["end"] == "horizon" and o["frames"] == crash + 4 and o["min_gap_m"] > 0
        assert o["decision"] == "STOP" and o["then"] == "hold"
        assert v.replays == 1 + len(outcomes)  # the baseline, then each question once (cached after)
        v(avoided[0], "STOP")
        assert v.replays == 1 + len(outcomes)


def test_a_log_the_replay_does_not_reproduce_is_never_verified(crashed, tmp_path):
    ep, d = crashed
    # Other simulator settings draw other episode parameters: refused before simulating.
    src = source_from_episode(ep, SimConfig(steps=30, vehicles=30))
    assert "episode parameters" in replay(src).error
    # A logged decision that is not what was executed: the replay parts from the log one frame later.
    first = ep.frames[0].extras["decision"]
    ep.frames[0].extras["decision"] = "STOP" if first != "STOP" else "AC"
    v, _ = verifier_for_episode(ep, d)
    with v:
        assert not v.reproduced and v.baseline["diverged_at"] == 1
        assert v(2, "DC")["error"].startswith("no verification: the replay parts from the log at frame 1")
    ep.frames[0].extras["decision"] = first
    # What a replay needs is named when it is missing.
    third = ep.frames[3].extras.pop("decision")
    assert "frames [3] lack extras.decision" in why_not_replayable(ep)
    ep.frames[3].extras["decision"] = third
    assert verifier_for_episode(ep, tmp_path)[1].startswith("no collect_config.yaml")
    ep.source = "nuscenes"
    assert verifier_for_episode(ep, d) == (None, "source 'nuscenes' is not the simulator")
