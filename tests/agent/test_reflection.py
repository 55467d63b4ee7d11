import json

import pytest

from workbench.agent.memory import MemoryBank
from workbench.agent.memory_config import MemoryConfig, ReflectionConfig
from workbench.agent.reflection import (
    accident_queue,
    collision_object,
    reflect_episode,
    safe_action,
    verification_counts,
)
from workbench.agent.teachers import AnalyticTeacher
from workbench.builders.memory.bank import build_memory
from workbench.config import load_config
from workbench.errors import ConfigError
from workbench.logs.schema import Box3D, Ego, Frame, Object
from workbench.logs.spec import adhoc_spec
from workbench.testing.drive_logs import synthetic_episode, write_synthetic_logs

# The constant-deceleration check on the logged future alone (logs without a simulator); replay-verified
# reflection is tested below with a stand-in for the replay and in tests/sim on the simulator itself.
PHYSICS = ReflectionConfig(enabled=True, verify="physics")


def frames_at(hz, seconds):
    return [Frame("e", i, int(i * 1e6 / hz)) for i in range(int(seconds * hz) + 1)]


def test_queue_is_the_last_m_frames_at_1hz():
    fr = frames_at(10, 12.0)  # 121 frames, crash at t = 12 s
    q = accident_queue(fr, 120, m=10, hz=1.0)
    assert [fr[j].timestamp_us for j in q] == [int(t * 1e6) for t in range(2, 12)]
    # A short log gives fewer frames; nothing before the log starts. The clock starts with the episode: the
    # first frame is queued, and so is the frame half a second before the crash.
    fr = frames_at(10, 3.5)
    assert [fr[j].timestamp_us / 1e6 for j in accident_queue(fr, 35, m=10)] == [0.0, 1.0, 2.0, 3.0]
    fr = frames_at(2, 1.5)  # an accident at the fourth decision of a 2 Hz loop
    assert accident_queue(fr, 3, m=10) == [0, 2]
    # Frames handed over from later in the episode keep the episode's clock (start_us), not their own.
    fr = frames_at(2, 20.0)[15:]  # t = 7.5 .. 20 s, crash at 20 s
    q = [fr[j].timestamp_us / 1e6 for j in accident_queue(fr, len(fr) - 1, m=10, start_us=0)]
    assert q == [float(t) for t in range(10, 20)]
    q = [fr[j].timestamp_us / 1e6 for j in accident_queue(fr, len(fr) - 1, m=10)]
    assert q == [t + 0.5 for t in range(10, 20)]
    # Irregular timestamps: the latest frame at or before each second.
    fr = [Frame("e", i, t) for i, t in enumerate([0, 700_000, 1_300_000, 2_200_000, 3_000_000])]
    assert accident_queue(fr, 4, m=3) == [0, 1, 2]
    fr = [Frame("e", i, t) for i, t in enumerate([0, 2_500_000, 3_000_000])]
    assert accident_queue(fr, 2, m=3) == [0]  # a gap in the log: the same frame is not queued twice


def obj(tid, x, y=0.0, cat="car"):
    return Object(tid, cat, Box3D((x, y, 0.8), (4.0, 1.9, 1.5)))


def test_collision_object():
    f = Frame("e", 0, 0, objects=[obj("far", 30), obj("near", 4.5), obj("named", 10), obj("beside", 1.0, 3.6)])
    assert collision_object(f).track_id == "near"  # least box clearance, not least centre distance
    f.objects[0].attributes.append("vehicle.crashed")
    assert collision_object(f).track_id == "far"
    f.extras["collision_track_id"] = "named"
    assert collision_object(f).track_id == "named"
    assert collision_object(Frame("e", 0, 0)) is None


@pytest.mark.parametrize("x,y,speed,original,expected", [
    (40.0, 0.0, 10.0, "AC", "DC"),  # far ahead: slow down
    (12.0, 0.0, 10.0, "AC", "STOP"),  # 10 m gap < 10²/8 + 2 m stopping need
    (20.0, 3.5, 10.0, "LCL", "IDLE"),  # the target lane was occupied: abort the change
    (-6.0, 0.0, 5.0, "STOP", "IDLE"),  # rear-ended while braking
    (1.0, 3.0, 10.0, "IDLE", "DC"),  # beside, close
])
def test_safe_action(x, y, speed, original, expected):
    f = Frame("e", 0, 0, ego=Ego(speed=speed))
    new, rule, why = safe_action(f, obj("o", x, y), original, ReflectionConfig())
    assert new == expected and why
    assert safe_action(f, None, "AC", ReflectionConfig())[0] == "DC"


def test_reflect_episode_prompt_and_corrections():
    ep = synthetic_episode("crash", 60, crash=True)
    crash = next(f for f in ep.frames if f.crashed)
    cfg = MemoryConfig(reflection=PHYSICS)
    rows = reflect_episode(ep, "ds", "train", cfg, {}, AnalyticTeacher())
    prompt, corrected = rows[0], rows[1:]
    assert prompt["kind"] == "prompt" and prompt["collision_track_id"] == "lead"
    assert prompt["accident_frame_index"] == crash.index
    assert len(prompt["queue"]) == min(10, int(crash.timestamp_us / 1e6))
    assert [q["seconds_before"] for q in prompt["queue"]] == sorted((q["seconds_before"] for q in prompt["queue"]),
                                                                    reverse=True)
    user = prompt["messages"][1]["content"]
    assert "collided with a car (track lead)" in user and user.count("## Decision") == len(prompt["queue"])
    assert corrected, "the ego never braked for the closing lead car, so something must be corrected"
    queued = {q["id"]: q for q in prompt["queue"]}
    for c in corrected:
        assert c["kind"] == "corrected" and c["origin"] == "reflection" and c["outcome"] == "ok"
        orig = queued[c["extras"]["reflection_of"]]
        assert c["decision"] != orig["decision"] == c["extras"]["original_decision"]
        assert c["decision"] in ("DC", "STOP") and c["id"].endswith("#reflection")
        assert f"### t-{orig['seconds_before']:.0f}s" in prompt["reference"]
    # The agent's own logged decisions win over the bank's.
    for f in ep.frames:
        f.extras["decision"] = "AC"
        f.extras["reasoning"] = "Go."
    rows = reflect_episode(ep, "ds", "train", cfg, {}, AnalyticTeacher())
    assert all(q["decision"] == "AC" and q["agent"] for q in rows[0]["queue"])
    # Accelerating into the lead car is always wrong, but 1 s before the crash (10 m behind a car 5.5 m/s
    # slower) not even 6 m/s² braking avoids it: that frame gets no correction.
    assert [c["extras"]["seconds_before_accident"] for c in rows[1:]] == [5.0, 4.0, 3.0, 2.0]
    assert rows[1]["extras"]["earliest_avoidable"] and not rows[2]["extras"]["earliest_avoidable"]
    assert all(c["extras"]["reflection_physics"]["required_decel_mps2"] <= 6.0 for c in rows[1:])
    assert reflect_episode(synthetic_episode("ok", 20), "ds", "train", cfg, {}, AnalyticTeacher()) == []
    # A non-action "decision" (the simulator logs the policy name there) is ignored, not a hole in the queue.
    for f in ep.frames:
        f.extras["decision"] = "EXPERT"
    rows = reflect_episode(ep, "ds", "train", cfg, {}, AnalyticTeacher())
    assert len(rows[0]["queue"]) == len(prompt["queue"]) and not any(q["agent"] for q in rows[0]["queue"])


def test_build_memory_with_reflection(tmp_path):
    logs = write_synthetic_logs(tmp_path / "logs", 4, 40, crash_every=2)
    # Synthetic logs have no simulator to replay them: by default nothing is written, and the stats say why.
    stats = build_memory(adhoc_spec("native", str(logs)), tmp_path / "b0",
                         load_config(MemoryConfig, {}, ["reflection.enabled=true"]))
    assert "reflection" not in stats["origins"]
    assert stats["reflection"]["verification"] == {
        "accidents": 2, "verified": 0, "unverified_written": 0, "unverified_dropped": 5, "avoidable": 0,
        "corrected": 0, "corrected_at_earliest": 0, "facts_gaps": 0, "avoidable_unobserved": 0, "unavoidable": 0,
        "not_verifiable": 2, "fragile_frames": 0, "share_corrected_at_earliest": None,
        "per_accident": stats["reflection"]["verification"]["per_accident"]}
    assert [(a["avoidable"], a["error"][:9]) for a in stats["reflection"]["verification"]["per_accident"]] == [
        (False, "no replay")] * 2
    prompts = [json.loads(x) for x in (tmp_path / "b0" / "reflection" / "prompts.jsonl").read_text().splitlines()]
    assert all(p["verification"]["error"].startswith("no replay: source") for p in prompts)
    assert all(p["reference"].startswith("No correction could be verified: no replay") for p in prompts)
    stats = build_memory(adhoc_spec("native", str(logs)),
                         tmp_path / "b", load_config(MemoryConfig, {}, ["reflection.enabled=true",
                                                                        "reflection.verify=physics"]))
    assert stats["reflection"]["verification"]["unverified_written"] == stats["origins"]["reflection"] > 0
    prompts = [json.loads(x) for x in (tmp_path / "b" / "reflection" / "prompts.jsonl").read_text().splitlines()]
    assert len(prompts) == 2 == stats["reflection"]["prompts"]
    bank = MemoryBank.load(tmp_path / "b")
    refl = [e for e in bank if e.origin == "reflection"]
    assert refl and stats["origins"]["reflection"] == len(refl)
    ids = {e.id for e in bank}
    assert all(e.extras["reflection_of"] in ids for e in refl)
    stats2 = build_memory(adhoc_spec("native", str(logs)),
                          tmp_path / "b2", load_config(MemoryConfig, {}, ["reflection.enabled=true",
                                                                           "reflection.verify=physics",
                                                                           "reflection.add_to_bank=false"]))
    assert "reflection" not in stats2["origins"] and stats2["reflection"]["prompts"] == 2
    with pytest.raises(ConfigError):
        load_config(ReflectionConfig, {}, ["m=0"])
    with pytest.raises(ConfigError, match="FLY"):
        load_config(ReflectionConfig, {}, ["replay_candidates=[DC,FLY]"])


@pytest.mark.parametrize("x,y,speed,original,expected", [
    (12.0, 0.0, 10.0, "STOP", "STOP"),  # already the safe action: kept, never "corrected" to DC
    (40.0, 0.0, 10.0, "STOP", "STOP"),  # more cautious than the DC the object calls for: kept
    (10.4, -3.1, 2.6, "LCL", "STOP"),  # object on the right: a left change is no abort, but it is 6 m ahead
    (10.4, 3.5, 2.6, "LCR", "STOP"),
    (7.6, -5.1, 4.0, "AC", "STOP"),  # ahead off the lane (it later entered the path), 4 m clearance
    (-6.0, 0.0, 5.0, "IDLE", "IDLE"),  # rear-ended while not braking: nothing to correct
    (-40.0, 0.0, 5.0, "DC", "DC"),  # a follower 35 m back (8.5 m/s x 2 s + 2 m = 19 m) is no reason
    (-20.0, 0.0, 5.0, "DC", "IDLE"),  # ... one 15 m back is
])
def test_safe_action_keeps_safe_originals(x, y, speed, original, expected):
    f = Frame("e", 0, 0, ego=Ego(speed=speed))
    o = obj("o", x, y)
    o.velocity = (8.5, 0.0)
    new, rule, why = safe_action(f, o, original, ReflectionConfig())
    assert new == expected
    assert bool(why) == (new != original)


def test_crossing_object_ahead_cites_yielding():
    f = Frame("e", 0, 0, ego=Ego(speed=4.0))  # stopping need 4²/8 + 2 = 4 m
    o = Object("x", "car", Box3D((9.0, 6.0, 0.8), (4.0, 1.9, 1.5)), lane_relation="crossing")  # 6.1 m clearance
    new, rule, why = safe_action(f, o, "IDLE", ReflectionConfig())
    assert (new, rule) == ("STOP", "yield_crossing") and "in the path I am about to take" in why
    assert "closer than 8 m" in why and "stopping distance" not in why
    o.box = Box3D((5.0, 0.0, 0.8), (4.0, 1.9, 1.5))  # 3 m gap in my lane
    new, rule, why = safe_action(f, o, "IDLE", ReflectionConfig())
    assert (new, rule) == ("STOP", "safe_gap") and "is 3 m ahead in my lane, within my stopping distance of 4 m" in why
    f.ego.speed, o.box = 5.0, Box3D((-8.0, 0.0, 0.8), (4.0, 1.9, 1.5))  # rear-ended while stopping
    o.velocity = (6.0, 0.0)
    assert safe_action(f, o, "STOP", ReflectionConfig())[:2] == ("IDLE", "keep_lane")


def test_corrected_reasoning_does_not_know_the_future():
    ep = synthetic_episode("crash", 60, crash=True)
    cfg = MemoryConfig(reflection=PHYSICS)
    rows = reflect_episode(ep, "ds", "train", cfg, {}, AnalyticTeacher())
    prompt, corrected = rows[0], rows[1:]
    assert corrected
    for c in corrected:
        assert "a collision" not in c["reasoning"] and "accident" not in c["reasoning"]
        assert c["reasoning"].endswith(f"({c['decision']}).") and "Rule: " in c["reasoning"]
        assert "which led to the accident" in c["extras"]["reflection_note"]
        assert f"Reflection: {c['extras']['reflection_note']} {c['reasoning']}" in prompt["reference"]


def _straight_episode(v0, obstacle_x, seconds, *, hz=2.0, left_free=False, crash_at=None):
    """Ego at v0 m/s along world x (never braking) towards a crashed car standing at world x = obstacle_x;
    frames at ``hz``; the last frame is the crash. With ``left_free`` the left lane is known and empty."""
    from workbench.logs.schema import Episode

    frames = []
    n = int(seconds * hz)
    for i in range(n + 1):
        x = v0 * i / hz if crash_at is None else crash_at - v0 * (n - i) / hz
        car = Object("c", "car", Box3D((obstacle_x - x, 0.0, 0.75), (5.0, 2.0, 1.5)), attributes=["vehicle.crashed"],
                     lane_relation="ego_lane")
        extras = {"speed_limit_mps": v0, "adjacent_lanes": {"left": left_free, "right": False}}
        frames.append(Frame("s", i, int(i * 1e6 / hz), ego=Ego(position=(x, 0.0, 0.0), speed=v0, velocity=(v0, 0.0)),
                            objects=[car] if obstacle_x - x <= 70.0 else [], command="LANE_FOLLOW",
                            meta_action="IDLE", crashed=i == n, extras=extras))
    return Episode("s", "sim", "straight", hz, frames)


def test_corrections_respect_the_braking_bound():
    # 20 m/s towards a crashed car, crash after 12 s; D states it from a 60 m gap (t-3 s). Stopping from 20 m/s
    # takes 33 m at 6 m/s², so t-3 s (60 m) and t-2 s (40 m) can be corrected, t-1 s (20 m) cannot.
    ep = _straight_episode(20.0, 300.0, 12.0, crash_at=300.0 - 4.9)
    cfg = MemoryConfig(reflection=PHYSICS)
    rows = reflect_episode(ep, "ds", "train", cfg, {}, AnalyticTeacher())
    prompt, corrected = rows[0], rows[1:]
    assert len(prompt["queue"]) == 10 and prompt["queue_complete"]
    assert corrected, "the car is seen at 60 m: braking at <= 6 m/s² can stop the ego"
    for c in corrected:
        gap = 20.0 * c["extras"]["seconds_before_accident"]  # bumper gap at that frame
        assert c["extras"]["reflection_physics"]["required_decel_mps2"] <= 6.0
        assert 20.0 ** 2 / (2 * 6.0) < gap, "a STOP the brakes cannot deliver is no correction"
        assert c["decision"] == "STOP" and c["extras"]["original_decision"] == "IDLE"
        assert "In my way is a crashed car" in c["reasoning"] and "a crashed car" in c["description"]
    assert [c["extras"]["seconds_before_accident"] for c in corrected] == [3.0, 2.0]
    assert corrected[0]["extras"]["earliest_avoidable"]
    # A free left lane is taken (the rule table's evade row) while the car is >= 1.5 s away.
    ep = _straight_episode(20.0, 300.0, 12.0, crash_at=300.0 - 4.9, left_free=True)
    rows = reflect_episode(ep, "ds", "train", cfg, {}, AnalyticTeacher())
    assert [c["decision"] for c in rows[1:]] == ["LCL", "LCL"] and "Left lane: no vehicle within range" in rows[1]["reasoning"]


def test_short_episode_says_so_and_unavoidable_accidents_are_not_corrected():
    ep = _straight_episode(25.0, 40.0, 1.5, crash_at=40.0 - 4.9)  # 37 m of room at 25 m/s: nothing avoids it
    cfg = MemoryConfig(reflection=PHYSICS)
    rows = reflect_episode(ep, "ds", "train", cfg, {}, AnalyticTeacher())
    prompt = rows[0]
    assert len(rows) == 1 and len(prompt["queue"]) == 2 and not prompt["queue_complete"]
    assert "only 2 of 10 frames" in prompt["queue_note"] and prompt["queue_note"] in prompt["messages"][1]["content"]
    assert prompt["reference"].startswith("No queued decision could have avoided the accident")
    # The queued frame carries D, R and S: the bank's D, the executed IDLE and a reasoning (never empty).
    q = prompt["queue"][0]
    assert q["description"] and q["reasoning"] and q["decision"] == "IDLE"


class FakeReplay:
    """A stand-in for the simulator's replay (``workbench.sim.replay.Verifier``): ``avoids(frame_index,
    decision)`` says which replays end without the collision (None asks for the logged decision: the control);
    ``fragile(frame_index, decision, then, hold_s)`` which of those collide after all in another continuation
    than the verifier's own; an avoiding replay keeps ``gap`` m from the object."""

    def __init__(self, avoids, error=None, fragile=None, gap=3.25):
        self.avoids, self.error, self.fragile, self.gap, self.calls = avoids, error, fragile, gap, []

    def __call__(self, frame_index, decision, *, then=None, hold_s=None):
        other = then is not None or hold_s is not None
        self.calls.append((frame_index, decision, then, hold_s) if other else (frame_index, decision))
        ok = self.avoids(frame_index, decision) and not (other and self.fragile is not None
                                                         and self.fragile(frame_index, decision, then, hold_s))
        return {"collided": not ok, "min_gap_m": self.gap if ok else 0.1, "frames": 26 if ok else 24,
                "end": "horizon" if ok else "collision", "crash_index": None if ok else 24, "error": self.error}


def _replayed(avoids, error=None, fragile=None, gap=3.25, ep=None):
    # 20 m/s towards a crashed car, frames at 2 Hz, crash at frame 24; the car is logged and D states it from
    # t-3 s (frame 18, a 60 m gap)
    ep = ep or _straight_episode(20.0, 300.0, 12.0, crash_at=300.0 - 4.9)
    fake = FakeReplay(avoids, error, fragile, gap)
    rows = reflect_episode(ep, "ds", "train", MemoryConfig(reflection=ReflectionConfig(enabled=True)), {},
                           AnalyticTeacher(), fake)
    return rows[0], rows[1:], fake


COUNTS = {"accidents": 1, "verified": 0, "unverified_written": 0, "unverified_dropped": 0, "avoidable": 0,
          "corrected": 0, "corrected_at_earliest": 0, "facts_gaps": 0, "avoidable_unobserved": 0, "unavoidable": 0,
          "not_verifiable": 0, "fragile_frames": 0}


def test_corrections_are_written_only_where_the_replay_avoids_the_accident():
    prompt, corrected, fake = _replayed(lambda j, d: d == "STOP" and 18 <= j <= 20 or d == "DC" and j == 20)
    v = prompt["verification"]
    assert [c["source_ref"]["frame_index"] for c in corrected] == [18, 20]
    assert [c["decision"] for c in corrected] == ["STOP", "STOP"]  # the physics' proposal is replayed first
    assert v["verified"] == 2 and v["corrected"] and v["corrected_at_earliest"] and v["corrected_frame_index"] == 18
    assert v["earliest_avoiding"] == {"frame_index": 18, "seconds_before": 3.0, "decision": "STOP", "stated": True,
                                      "min_gap_m": 3.25}
    assert v["unverified_dropped"] == 0 and v["error"] is None
    variants = [{"then": "teacher", "hold_s": 1.5}, {"then": "hold", "hold_s": 1.0}]
    assert v["robust"] == {"min_gap_m": 1.0, "variants": variants}
    first = corrected[0]["extras"]
    assert first["verified"] and first["earliest_avoidable"] and not corrected[1]["extras"]["earliest_avoidable"]
    brief = {"collided": False, "min_gap_m": 3.25, "frames": 26, "end": "horizon", "crash_index": None}
    assert first["replay"] == {"frame_index": 18, "decision": "STOP", "collided": False, "min_gap_m": 3.25,
                               "frames": 26, "end": "horizon", "then": "teacher", "hold_s": 1.0,
                               "control": {"collided": True, "min_gap_m": 0.1, "frames": 24, "end": "collision",
                                           "crash_index": 24, "decision": "IDLE"},
                               "robust": {"min_gap_m": 1.0, "variants": [v | brief for v in variants]}}
    assert "replayed with STOP here (held 1 s, then the teacher), the ego does not collide and keeps at least 3.2 m " \
           "from it, held 1.5 s or held to the end as well" in first["reflection_note"]
    assert first["reflection_physics"]["required_decel_mps2"] <= 6.0
    assert (18, "STOP", "teacher", 1.5) in fake.calls and (18, "STOP", "hold", 1.0) in fake.calls
    # t-1 s: the control and every candidate collide (the left and right lanes are not known to exist)
    last = next(f for f in v["frames"] if f["frame_index"] == 22)
    assert last["found"] is None and [t["decision"] for t in last["tried"]] == ["DC", "STOP"]
    assert (22, None) in fake.calls and (22, "LCL") not in fake.calls
    # frames where the car is not logged yet are replayed too (nothing avoids there), but never corrected
    assert {f["frame_index"] for f in v["frames"] if not f["stated"]} == set(range(4, 18, 2))
    assert {f["frame_index"] for f in v["frames"] if not f["observable"]} == set(range(4, 18, 2))
    assert verification_counts([prompt]) == COUNTS | {"verified": 2, "avoidable": 1, "corrected": 1,
                                                      "corrected_at_earliest": 1}
    table = verification_counts([prompt], per_accident=True)
    assert table["share_corrected_at_earliest"] == 1.0
    assert table["per_accident"] == [{
        "id": "ds/s/accident@24", "collision_track_id": "c", "accident_frame_index": 24, "avoidable": True,
        "earliest_frame_index": 18, "earliest_seconds_before": 3.0, "earliest_decision": "STOP",
        "earliest_stated": True, "corrected_frame_index": 18, "corrected_at_earliest": True,
        "unobserved_frame_index": None, "fragile_frames": [], "error": None}]


def test_an_avoidance_that_hinges_on_the_replay_timing_does_not_count():
    # STOP at t-3 s avoids the car only when handed back to the teacher after exactly 1 s; at t-2 s it avoids
    # held longer and held to the end as well.
    prompt, corrected, _ = _replayed(lambda j, d: d == "STOP" and j in (18, 20),
                                     fragile=lambda j, d, then, hold_s: j == 18 and hold_s == 1.5)
    v = prompt["verification"]
    assert [c["source_ref"]["frame_index"] for c in corrected] == [20]
    assert v["earliest_avoiding"]["frame_index"] == 20 and v["corrected_at_earliest"]
    assert v["fragile_frames"] == [18] and v["unverified_dropped"] == 1  # the physics' t-3 s STOP
    f18 = next(f for f in v["frames"] if f["frame_index"] == 18)
    stop = next(t for t in f18["tried"] if t["decision"] == "STOP")
    assert f18["found"] is None and f18["fragile"] == "STOP"
    assert stop["robust"]["robust"] is False and stop["robust"]["why"] == "held 1.5 s it collides"
    assert [x["then"] for x in stop["robust"]["variants"]] == ["teacher"]  # the first failure ends the test
    assert corrected[0]["extras"]["earliest_avoidable"]
    # An avoidance the policy after the decision brings about (held to the end the decision collides) is none.
    prompt, corrected, _ = _replayed(lambda j, d: d == "STOP" and j == 20,
                                     fragile=lambda j, d, then, hold_s: then == "hold")
    assert corrected == [] and prompt["verification"]["fragile_frames"] == [20]
    f20 = next(f for f in prompt["verification"]["frames"] if f["frame_index"] == 20)
    assert next(t for t in f20["tried"] if t["decision"] == "STOP")["robust"]["why"] == "held to the end it collides"
    # A near miss (0.5 m of clearance) is no avoidance either, and needs no further replay to say so.
    prompt, corrected, fake = _replayed(lambda j, d: d == "STOP" and j == 18, gap=0.5)
    v = prompt["verification"]
    assert corrected == [] and not v["avoidable"] and v["fragile_frames"] == [18]
    assert not any(len(c) == 4 for c in fake.calls)
    assert prompt["reference"].startswith("No queued decision could have avoided the accident") and \
        "misses it only by the replay's exact timing or the policy after it (frames 18)" in prompt["reference"]
    assert verification_counts([prompt]) == COUNTS | {"unavoidable": 1, "fragile_frames": 1, "unverified_dropped": 2}


def test_a_frame_whose_own_decision_did_not_cause_the_accident_is_not_corrected():
    # With the logged decision held at t-3 s the replay avoids it: that decision needs no correction.
    prompt, corrected, _ = _replayed(lambda j, d: (d is None and j == 18) or (d == "STOP" and 18 <= j <= 20))
    assert [c["source_ref"]["frame_index"] for c in corrected] == [20]
    f18 = next(f for f in prompt["verification"]["frames"] if f["frame_index"] == 18)
    assert f18["control"]["collided"] is False and f18["tried"] == []


def test_unavoidable_only_when_no_replayed_decision_avoids_it():
    prompt, corrected, fake = _replayed(lambda j, d: False)
    assert corrected == [] and prompt["verification"]["avoidable"] is False
    assert prompt["reference"].startswith("No queued decision could have avoided the accident: each replayed with "
                                          "DC, STOP, LCL, LCR, IDLE instead")
    assert verification_counts([prompt]) == COUNTS | {"unavoidable": 1, "unverified_dropped": 2}  # t-3 s, t-2 s
    assert {j for j, *_ in fake.calls} == set(range(4, 24, 2))  # every queued frame was replayed
    # Avoidable only where the scene does not show the car yet (braking 7 s before, 144 m from it): reported,
    # but the accident is not avoidable from what the frames show, and nothing is written.
    prompt, corrected, _ = _replayed(lambda j, d: d == "DC" and j == 10)
    v = prompt["verification"]
    assert corrected == [] and not v["avoidable"] and not v["corrected"] and not v["corrected_at_earliest"]
    assert v["earliest_avoiding"] is None
    assert v["unobserved_avoiding"] == {"frame_index": 10, "seconds_before": 7.0, "decision": "DC"}
    assert prompt["reference"].startswith("Replayed with DC 7 s before the accident") and \
        "does not show the collision object" in prompt["reference"]
    table = verification_counts([prompt], per_accident=True)
    assert table["avoidable_unobserved"] == 1 and table["unavoidable"] == 0 and table["avoidable"] == 0
    assert table["share_corrected_at_earliest"] is None and table["per_accident"][0]["unobserved_frame_index"] == 10


def _passing_car_episode():
    """The straight episode, but the ego is hit by a car two lanes to its left (8 m), which the frames log from
    t-5 s on at 10 m ahead: in the facts' range, on no lane D describes, so D never names it."""
    ep = _straight_episode(20.0, 300.0, 12.0, crash_at=300.0 - 4.9)
    for f in ep.frames:
        f.objects = [o for o in f.objects if o.track_id != "c"]
        if f.index >= 14:
            f.objects.append(Object("p", "car", Box3D((10.0, 8.0, 0.75), (5.0, 2.0, 1.5)), velocity=(20.0, 0.0)))
    ep.frames[-1].extras["collision_track_id"] = "p"
    return ep


def test_an_avoiding_frame_whose_description_does_not_name_the_object_is_a_facts_gap():
    prompt, corrected, _ = _replayed(lambda j, d: d == "DC" and j >= 14, ep=_passing_car_episode())
    v = prompt["verification"]
    assert corrected == [] and v["avoidable"] and not v["corrected"]
    assert v["earliest_avoiding"] == {"frame_index": 14, "seconds_before": 5.0, "decision": "DC", "stated": False,
                                      "min_gap_m": 3.25}
    assert prompt["reference"].startswith("Replayed with DC 5 s before the accident") and \
        "does not state the collision object there" in prompt["reference"]
    table = verification_counts([prompt], per_accident=True)
    assert table["facts_gaps"] == 1 and table["avoidable"] == 1 and table["corrected_at_earliest"] == 0
    assert table["share_corrected_at_earliest"] == 0.0
    line = table["per_accident"][0]
    assert (line["earliest_frame_index"], line["earliest_stated"], line["corrected_frame_index"]) == (14, False, None)


def test_nothing_is_written_without_a_replay_that_reproduces_the_log():
    ep = _straight_episode(20.0, 300.0, 12.0, crash_at=300.0 - 4.9)
    cfg = MemoryConfig(reflection=ReflectionConfig(enabled=True))
    rows = reflect_episode(ep, "ds", "train", cfg, {}, AnalyticTeacher())
    assert len(rows) == 1 and rows[0]["verification"]["error"] == "no replay of this episode"
    assert rows[0]["verification"]["unverified_dropped"] == 2
    prompt, corrected, _ = _replayed(lambda j, d: True, error="no verification: the replay parts from the log")
    assert corrected == [] and prompt["reference"].startswith("No correction could be verified: no verification")
    assert verification_counts([prompt])["not_verifiable"] == 1
