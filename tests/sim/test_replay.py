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


def test_the_logged_policy_takes_over_with_its_memory(tmp_path):
    """Handed back to the teacher right after its own logged decision, a teacher episode replays as logged, from
    every frame: the teacher is shown the frames driven as logged, so it carries on its lane changes and STOPs
    as it did. A policy whose decisions are not the log's (the expert here) takes over without that memory."""
    ep, _ = _collected(tmp_path, "teacher", 5)
    src = source_from_episode(ep, dataclasses.replace(SIM, scenario="highway"))
    plain = replay(src, margin_s=0.0)
    lane_changes = [f.index for f in ep.frames if f.extras["decision"] in ("LCL", "LCR")]
    assert lane_changes, "the episode changes lanes: the teacher's memory matters"
    for j in sorted(src.decisions)[:-1]:
        out = replay(src, j, src.decisions[j], then="teacher", hold_s=0.5, margin_s=0.0)
        assert (out.collided, out.crash_index, out.frames, out.end) == (plain.collided, plain.crash_index,
                                                                       plain.frames, plain.end), j
        assert out.min_gap_m == pytest.approx(plain.min_gap_m, abs=1e-9), j
    assert replay(src, 2, src.decisions[2], then="expert", hold_s=0.5, margin_s=0.0).error is None


def test_a_verifier_answers_for_another_hold_time(tmp_path):
    ep, d = _collected(tmp_path, "random", 1)  # the crash of the module's fixture, unmodified
    v, _ = verifier_for_episode(ep, d, then="teacher", hold_s=1.0)
    with v:
        base = v(3, "STOP")
        other = v(3, "STOP", hold_s=1.5)
        assert (base["hold_s"], other["hold_s"]) == (1.0, 1.5) and base["then"] == other["then"] == "teacher"
        assert v.replays == 3  # the baseline, then one replay per hold time
        assert v(3, "STOP", hold_s=1.0) == base and v.replays == 3
        held = v(3, "STOP", then="hold")
        assert held["then"] == "hold" and v.replays == 4


def test_a_preset_episode_replays_on_the_preset_road(tmp_path):
    """A ``dilu`` episode (4 lanes, 15 vehicles) replays with the preset's settings, not plain highway's."""
    out = tmp_path / "dilu"
    collect(CollectConfig(scenarios=["dilu"], episodes=1, seed=0, policy="expert",
                          sim=SimConfig(image_width=64, image_height=48)), out, progress=False)
    d = finished_episode_dirs(out)[0]
    ep = read_episode_dir(d)
    assert ep.map_name == "dilu" and ep.extras["scenario"] == "highway" and ep.extras["end"] == "crashed"
    v, why = verifier_for_episode(ep, d)
    assert why is None
    with v:
        assert v.reproduced, v.baseline
        assert v.src.sim.lanes == 4 and v.src.sim.vehicles == 15
