import random
import re

import pytest

from workbench.agent.facts import facts_from_frame
from workbench.agent.facts_text import describe_facts
from workbench.agent.rules import RULE_IDS, TABLE, Manoeuvre, decide, decide_frame
from workbench.agent.teachers import AnalyticTeacher, TeachRequest
from workbench.agent.vocabulary import ACTION_WORDS, TRAFFIC_RULES
from workbench.logs.schema import META_ACTIONS, Box3D, Ego, Frame, Object


def car(tid, x, y=0.0, vx=0.0, vy=0.0, lane=None, attrs=(), cat="car"):
    return Object(tid, cat, Box3D((x, y, 0.75), (5.0, 2.0, 1.5)), velocity=(vx, vy), attributes=list(attrs),
                  lane_relation=lane)


def frame(v, objects=(), limit=25.0, command="LANE_FOLLOW", left=None, right=None):
    ex = {"speed_limit_mps": limit} if limit is not None else {}
    if left is not None or right is not None:
        ex["adjacent_lanes"] = {k: b for k, b in (("left", left), ("right", right)) if b is not None}
    return Frame("e", 0, 0, ego=Ego(speed=v, velocity=(v, 0.0)), command=command, objects=list(objects), extras=ex)


RED = Object("tl", "traffic_light", Box3D((20.0, 4.0, 5.0), (0.5, 0.5, 1.0)), attributes=["traffic_light.red"])
FAR_RED = Object("tl", "traffic_light", Box3D((55.0, 4.0, 5.0), (0.5, 0.5, 1.0)), attributes=["traffic_light.red"])
SIGN = Object("s", "stop_sign", Box3D((15.0, 3.0, 1.0), (0.5, 0.5, 2.0)))
FAR_SIGN = Object("s", "stop_sign", Box3D((55.0, 3.0, 1.0), (0.5, 0.5, 2.0)))
CRASHED = car("c", 50.0, lane="ego_lane", attrs=["vehicle.crashed"])
SLOW = car("s", 40.0, vx=12.0, lane="ego_lane")

def braking_lead(v=25.0, left=True, right=False, accel=-6.0, lead_mps=20.0):
    """A lead 25 m ahead at ``lead_mps`` braking at ``-accel`` (the simulator logs it), the ego at ``v``."""
    f = frame(v, [car("b", 30.0, vx=lead_mps, lane="ego_lane")], left=left, right=right)
    f.extras["object_acceleration_mps2"] = {"b": accel}
    return f


def merging(v=27.0, x=30.0, vx=18.0):
    """The ego beside the merge's acceleration lane (it ends in 100 m), a car ahead in it at ``x`` m."""
    f = frame(v, [car("m", x, y=-4.0, vx=vx, lane="right_lane")], limit=28.0, left=False, right=False)
    f.extras["lane_kinds"] = {"right": {"kind": "acceleration", "ends_m": 100.0}, "left": {"kind": "none"}}
    return f


# One scene per rule (ego speed m/s, objects, limit, command, left / right lane existence).
SCENES = {
    "red_light_stop": frame(10.0, [RED]),  # 10² / 2(15.6 - 2) = 3.7 m/s² >= 2
    "red_light_approach": frame(10.0, [FAR_RED]),
    "stop_sign_stop": frame(8.0, [SIGN]),
    "stop_sign_approach": frame(8.0, [FAR_SIGN]),
    "evade_left": frame(25.0, [CRASHED], left=True),
    "evade_right": frame(25.0, [CRASHED], left=False, right=True),
    "obstacle_stop": frame(25.0, [CRASHED], left=False, right=False),  # needs 25² / 2(43 - 2) = 7.6 m/s²
    "obstacle_approach": frame(10.0, [car("c", 50.0, lane="ego_lane", attrs=["vehicle.stopped"])]),
    "yield_stop": frame(8.0, [car("x", 14.0, y=6.0, vy=-4.3, lane="crossing")], limit=10.0),
    "yield": frame(8.0, [car("x", 30.0, y=14.0, vy=-3.7, lane="crossing")], limit=10.0),
    "route_left": frame(20.0, [], command="CHANGE_LANE_LEFT", left=True),
    "route_right": frame(20.0, [], command="CHANGE_LANE_RIGHT", right=True),
    # stopping 2 m behind where it stops needs 25² / 2(25 + 20² / 12 - 2) = 5.6 m/s²
    "evade_braking_left": braking_lead(left=True),
    "evade_braking_right": braking_lead(left=False, right=True),
    "overtake_left": frame(22.0, [SLOW], left=True),
    "overtake_right": frame(22.0, [SLOW], left=False, right=True),
    "headway": frame(22.0, [SLOW], left=False, right=False),
    "merge_gap": merging(),  # 25 m ahead at 27 m/s: 0.9 s
    "over_limit": frame(28.0, []),
    "keep_right": frame(25.0, [car("r", 80.0, y=-3.5, vx=20.0, lane="right_lane")], right=True),  # 3.0 s ahead
    "route_wait": frame(20.0, [car("b", 0.0, y=3.5, vx=20.0, lane="left_lane")], command="CHANGE_LANE_LEFT"),
    "below_limit": frame(20.0, []),
    "keep": frame(25.0, []),
}


@pytest.mark.parametrize("rule_id", RULE_IDS)
def test_every_rule_fires_on_its_scene(rule_id):
    d = decide_frame(SCENES[rule_id])
    assert d.rule_id == rule_id
    assert d.action == next(r.action for r in TABLE if r.rule_id == rule_id)
    assert d.reasoning.endswith(f"Therefore I should {ACTION_WORDS[d.action]} ({d.action}).")
    assert f"Rule: {TRAFFIC_RULES[d.traffic_rule]}" in d.reasoning


def test_every_action_is_reachable():
    assert {decide_frame(f).action for f in SCENES.values()} == set(META_ACTIONS)


def _numbers(text):
    for r in TRAFFIC_RULES.values():
        text = text.replace(r, "")
    return set(re.findall(r"\d+(?:\.\d+)?", text))


@pytest.mark.parametrize("rule_id", RULE_IDS)
def test_reasoning_cites_only_numbers_the_description_states(rule_id):
    facts = facts_from_frame(SCENES[rule_id])
    d = decide(facts)
    for seed in range(3):
        desc = describe_facts(facts, random.Random(seed))
        assert _numbers(d.reasoning) <= _numbers(desc), (rule_id, d.reasoning, desc)


def test_stop_is_physical():
    # A crashed car 150 m ahead is beyond range; 54 m ahead at 25 m/s (needs 25² / 2(54 - 2) = 6.0 m/s²) the ego
    # must stop now; at 10 m/s the car 45 m ahead needs 1.2 m/s²: slow down (DC), a STOP later.
    assert decide_frame(frame(22.0, [car("c", 150.0, lane="ego_lane", attrs=["vehicle.crashed"])],
                              left=False, right=False)).action == "AC"
    assert decide_frame(frame(25.0, [car("c", 59.0, lane="ego_lane", attrs=["vehicle.crashed"])],
                              left=False, right=False)).action == "STOP"
    assert decide_frame(frame(10.0, [CRASHED], left=False, right=False)).action == "DC"
    # Standing behind it: hold when close, and a free lane takes the ego around it.
    close = [car("c", 12.0, lane="ego_lane", attrs=["vehicle.crashed"])]
    assert decide_frame(frame(0.0, close, left=False, right=False)).rule_id == "obstacle_stop"
    assert decide_frame(frame(0.0, close, left=True)).rule_id == "evade_left"
    # Too close to swerve (25 m at 25 m/s = 1.0 s < 1.5 s): stop even though the left lane is free.
    near = [car("c", 30.0, lane="ego_lane", attrs=["vehicle.crashed"])]
    assert decide_frame(frame(25.0, near, left=True)).rule_id == "obstacle_stop"


def test_overtake_needs_a_better_lane():
    # The left lane holds an equally slow car just ahead of the lead's position: no gain, keep the gap.
    blocked = [SLOW, car("l", 42.0, y=3.5, vx=12.0, lane="left_lane")]
    assert decide_frame(frame(22.0, blocked, left=True, right=False)).rule_id == "headway"
    # Pulling away fast lead at a short gap is no reason to brake.
    assert decide_frame(frame(20.0, [car("a", 30.0, vx=24.0, lane="ego_lane")], limit=22.0)).action == "IDLE"


def test_analytic_teacher_decides_with_the_table():
    f = SCENES["overtake_left"]
    facts = facts_from_frame(f)
    req = TeachRequest(id="r", description=describe_facts(facts, random.Random(0)), ego_text="", facts=facts)
    res = AnalyticTeacher().teach([req])[0]
    d = decide(facts)
    assert (res.decision, res.reasoning, res.rule, res.rule_id) == (d.action, d.reasoning, d.traffic_rule, d.rule_id)
    # Without facts, the request's own objects / speed / limit are used.
    req = TeachRequest(id="r", description="", ego_text="", objects=list(f.objects), speed_mps=22.0,
                       command="LANE_FOLLOW", speed_limit_mps=25.0)
    assert AnalyticTeacher().teach([req])[0].rule_id == "headway"  # no lane is known to exist


def test_keep_right_only_into_a_lane_that_is_no_worse():
    # The car ahead in the right lane is 1.4 s away and slower than the lead: staying is right (no re-overtake).
    near_slow = car("r", 40.0, y=-3.5, vx=15.0, lane="right_lane")
    lead = car("l", 60.0, vx=25.0, lane="ego_lane")
    assert decide_frame(frame(25.0, [near_slow, lead], right=True)).action != "LCR"
    # As fast as the lead and 2 s or more away: return right.
    same = car("r", 57.0, y=-3.5, vx=25.0, lane="right_lane")
    d = decide_frame(frame(25.0, [same, lead], right=True))
    assert (d.action, d.rule_id) == ("LCR", "keep_right")
    # No right lane, or a route lane change asked for: no keep-right.
    assert decide_frame(frame(25.0, [], right=False)).rule_id == "keep"
    assert decide_frame(frame(25.0, [], right=True, command="CHANGE_LANE_LEFT")).rule_id != "keep_right"


def test_yielding_at_a_standstill_holds_it():
    # Standing with crossing traffic passing close within 5 s: STOP (hold), never DC at 0 m/s.
    crossing = car("x", 8.0, y=12.0, vx=-2.0, vy=-3.0, lane="crossing")  # heads at ego: close in 4 s
    d = decide_frame(frame(0.0, [crossing], limit=10.0))
    assert (d.action, d.rule_id) == ("STOP", "yield_stop")
    assert decide_frame(frame(8.0, [car("x", 30.0, y=14.0, vy=-3.7, lane="crossing")], limit=10.0)).action == "DC"


def test_lane_existence_from_the_lane_index():
    # The simulator logs the ego's lane id (0 = leftmost) among lane_count lanes of its road.
    def lanes(lane_id, count):
        f = facts_from_frame(Frame("e", 0, 0, ego=Ego(speed=20.0, velocity=(20.0, 0.0)), command="LANE_FOLLOW",
                                   extras={"lane_id": lane_id, "lane_count": count, "speed_limit_mps": 25.0}))
        return f.left.exists, f.right.exists, f.left.free, f.right.free

    assert lanes(0, 3) == (False, True, False, True)
    assert lanes(1, 3) == (True, True, True, True)
    assert lanes(2, 3) == (True, False, True, False)
    assert lanes(0, 1) == (False, False, False, False)
    # From the leftmost of two free lanes on a clear road the teacher keeps right.
    ex = {"lane_id": 0, "lane_count": 2, "speed_limit_mps": 25.0}
    assert decide_frame(Frame("e", 0, 0, ego=Ego(speed=25.0, velocity=(25.0, 0.0)), extras=ex)).action == "LCR"


@pytest.mark.parametrize("reasoning", ["cited", "checklist"])
def test_yield_stops_only_when_the_ego_can_stop_before_the_conflict(reasoning):
    # The same crossing car passes close within 2 s; slow enough to stop first: STOP, too fast: DC. R and D state
    # the stopping time the choice rests on, so the two decisions never read alike.
    seen = set()
    for v in (6.0, 8.0, 10.0, 12.0):
        f = facts_from_frame(frame(v, [car("x", 14.0, y=6.0, vy=-4.3, lane="crossing")], limit=15.0))
        t = f.crossing[0].conflict_ttc_s
        assert t <= 2.0
        d = decide(f, reasoning=reasoning)
        assert d.action == ("STOP" if f.stop_time_s <= t else "DC"), (v, f.stop_time_s, t)
        assert f"stopping takes me {f.stop_time_s:.1f} s" in d.reasoning
        assert f"in {f.stop_time_s:.1f} s." in describe_facts(f, random.Random(0))
        seen.add(d.action)
    assert seen == {"STOP", "DC"}
    standing = decide(facts_from_frame(frame(0.3, [car("x", 8.0, y=12.0, vx=-2.0, vy=-3.0, lane="crossing")])),
                      reasoning=reasoning)
    assert standing.action == "STOP" and "I am standing" in standing.reasoning


# --------------------------------------------------------------------------------- manoeuvres under way

def test_a_lead_pulling_away_is_not_overtaken():
    # 19 m/s against the 25 m/s limit, 1.3 s ahead, the left lane free and empty: slower than the target, but
    # faster than the 17 m/s ego, so the gap grows: overtaking gains nothing.
    away = car("a", 30.0, vx=19.0, lane="ego_lane")
    for style in ("cited", "checklist"):
        d = decide(facts_from_frame(frame(17.0, [away], left=True, right=False)), reasoning=style)
        assert d.action not in ("LCL", "LCR") and d.rule_id == "keep", d.reasoning
        assert "pulls away" in d.reasoning
    # the same lead, the ego now faster than it (the gap shrinks): overtaken
    assert decide_frame(frame(22.0, [away], left=True, right=False)).rule_id == "overtake_left"
    # a lead at a steady gap (D: "at a steady gap", closing 0.1 m/s or less) is still overtaken
    steady = car("a", 30.0, vx=19.1, lane="ego_lane")
    assert decide_frame(frame(19.0, [steady], left=True, right=False)).rule_id == "overtake_left"


KEEP_RIGHT = SCENES["keep_right"]  # the table changes to the right lane here


@pytest.mark.parametrize("reasoning", ["cited", "checklist"])
def test_a_lane_change_back_within_the_hold_time_is_suppressed(reasoning):
    facts = facts_from_frame(KEEP_RIGHT)
    assert decide(facts, reasoning=reasoning).action == "LCR"
    just_left = Manoeuvre(last_lane_change=-1, since_lane_change_s=2.0)
    d = decide(facts, reasoning=reasoning, manoeuvre=just_left)
    assert d.action not in ("LCL", "LCR") and d.rule_id == "keep"
    assert "I have just changed to the left lane" in d.reasoning
    if reasoning == "checklist":  # a check of its own after the lanes, read by check_verdicts
        from workbench.agent.checklist import check_verdicts

        assert check_verdicts(d.reasoning)[1] == ("Manoeuvre", "I have just changed to the left lane, I do not "
                                                               "change back yet")
        assert ("Right lane", "I stay") in check_verdicts(d.reasoning)
    # the hold is over, or the last change went the same way: the table decides
    assert decide(facts, manoeuvre=Manoeuvre(last_lane_change=-1, since_lane_change_s=5.0)).action == "LCR"
    assert decide(facts, manoeuvre=Manoeuvre(last_lane_change=1, since_lane_change_s=1.0)).action == "LCR"
    # an overtake back to the right is held too: an obstacle ahead is braked for instead
    blocked = facts_from_frame(frame(25.0, [CRASHED], left=False, right=True))
    assert decide(blocked).rule_id == "evade_right"
    assert decide(blocked, manoeuvre=just_left).rule_id in ("obstacle_stop", "obstacle_approach")


@pytest.mark.parametrize("reasoning", ["cited", "checklist", "stepwise"])
def test_a_decision_mid_lane_change_continues_it(reasoning):
    changing = Manoeuvre(lane_change=-1, lane_change_rule="overtake", last_lane_change=-1, since_lane_change_s=0.5)
    behind_lead = frame(22.0, [car("n", 38.0, vx=20.0, lane="ego_lane")], left=False, right=False)  # 1.4 s, 15.5 s
    assert decide_frame(behind_lead).rule_id == "headway"
    away = frame(22.0, [car("n", 38.0, vx=24.0, lane="ego_lane")], left=False, right=False)  # 1.4 s, pulling away
    scenes = {**SCENES, "lead_pulling_away": away}
    for scene in ("keep_right", "below_limit", "lead_pulling_away", "keep", "over_limit"):
        d = decide(facts_from_frame(scenes[scene]), reasoning=reasoning, manoeuvre=changing)
        assert (d.action, d.rule_id, d.traffic_rule) == ("LCL", "continue_left", "overtake"), scene
        assert d.reasoning.endswith(f"Rule: {TRAFFIC_RULES['overtake']} Therefore I should "
                                    f"{ACTION_WORDS['LCL']} (LCL).")
        assert "changing to the left lane" in d.reasoning
    # a STOP the table asks for wins over the change, and so does braking for a lead the headway row brakes for
    # (the headway scene's: 1.6 s away, closing within 3.5 s; a lead 1.4 s away closing slowly): the change goes on
    d = decide(facts_from_frame(SCENES["obstacle_stop"]), reasoning=reasoning, manoeuvre=changing)
    assert (d.action, d.rule_id) == ("STOP", "obstacle_stop")
    for scene in (SCENES["headway"], behind_lead):
        d = decide(facts_from_frame(scene), reasoning=reasoning, manoeuvre=changing)
        assert (d.action, d.rule_id) == ("DC", "headway")
    right = decide(facts_from_frame(SCENES["keep"]), manoeuvre=Manoeuvre(lane_change=1))
    assert (right.action, right.rule_id, right.traffic_rule) == ("LCR", "continue_right", "safe_lane_change")


def test_a_stop_is_carried_through_to_a_standstill():
    stopping = Manoeuvre(stopping_rule="red_light")
    moving = decide(facts_from_frame(SCENES["below_limit"]), manoeuvre=stopping)  # the light went green
    assert (moving.action, moving.rule_id, moving.traffic_rule) == ("STOP", "continue_stop", "red_light")
    standing = decide(facts_from_frame(frame(0.0, [])), manoeuvre=stopping)  # stands: the table decides again
    assert (standing.action, standing.rule_id) == ("AC", "below_limit")


def test_a_car_ahead_in_the_acceleration_lane_is_given_room_to_merge():
    # 0.9 s ahead, 9 m/s slower, in a lane that ends: it will merge in ahead of the ego, which slows down for it
    d = decide_frame(SCENES["merge_gap"])
    assert (d.action, d.rule_id, d.traffic_rule) == ("DC", "merge_gap", "safe_gap")
    assert "it is the acceleration lane, which ends in 100 m" in d.reasoning and "0.9 s ahead of me" in d.reasoning
    assert decide_frame(merging(x=70.0)).rule_id == "keep"  # 2.4 s ahead: it has room
    assert decide_frame(merging(vx=30.0)).rule_id == "keep"  # pulling away at 3 m/s
    lead = frame(27.0, [car("m", 30.0, y=-4.0, vx=18.0, lane="right_lane"), car("l", 20.0, vx=27.0, lane="ego_lane")],
                 limit=28.0, left=False, right=False)
    lead.extras["lane_kinds"] = {"right": {"kind": "acceleration", "ends_m": 100.0}}
    assert decide_frame(lead).rule_id == "headway"  # the lead is nearer: it is what the ego keeps its gap to
    ordinary = frame(27.0, [car("m", 30.0, y=-4.0, vx=18.0, lane="right_lane")], limit=28.0, left=False, right=True)
    assert decide_frame(ordinary).rule_id != "merge_gap"  # an ordinary lane's car keeps to its lane
    checklist = decide(facts_from_frame(SCENES["merge_gap"]), reasoning="checklist").reasoning
    assert "Merging: it merges in close ahead, I make room (a car 25 m ahead in the right lane" in checklist


def test_a_lead_reached_within_3_s_is_braked_for_not_overtaken():
    # highway-3141-00036 frame 1: at 22.2 m/s a car 5 m ahead at 19.2 m/s (time to collision 1.7 s), the left lane
    # free: the lateral move would end in its back (it also moved left, and they collided); the headway row brakes.
    near = frame(22.2, [car("v0", 10.3, vx=19.2, lane="ego_lane")], limit=20.7, left=True, right=False)
    assert facts_from_frame(near).lead.ttc_s == 1.7
    d = decide_frame(near)
    assert (d.action, d.rule_id) == ("DC", "headway")
    assert decide_frame(SCENES["overtake_left"]).rule_id == "overtake_left"  # reached in 3.3 s: overtaken


def test_a_cut_in_during_a_lane_change_is_braked_for():
    # highway-3141-00036 frame 2: changing left at 22.2 m/s; the old lead moves left too, 3 m ahead in the right
    # lane now, its path crossing the ego's in 0.6 s: the change goes on braking (DC keeps the target lane).
    changing = Manoeuvre(lane_change=-1, lane_change_rule="overtake", last_lane_change=-1, since_lane_change_s=0.5)
    cut_in = frame(22.2, [car("v0", 8.3, y=-1.9, vx=17.6, vy=1.1, lane="right_lane")], limit=20.7, left=True,
                   right=True)
    cut_in.extras["path_conflicts"] = {"v0": {"t_s": 0.6}}
    d = decide(facts_from_frame(cut_in), manoeuvre=changing)
    assert (d.action, d.rule_id) == ("DC", "yield")
    cut_in.extras["path_conflicts"] = {"v0": {"t_s": None}}  # staying in its lane: the change is completed
    assert decide(facts_from_frame(cut_in), manoeuvre=changing).rule_id == "continue_left"


def test_a_ring_car_closing_from_behind_is_not_yielded_to():
    # roundabout-8642-00002 frames 12-17: in the ring at 7.8 m/s, a car entering 1 m behind from the right, its
    # path meeting the ego's in 1.9 s; the table stopped for it and was rear-ended. It is stated, not yielded to.
    behind = frame(7.8, [car("v3", -8.5, y=-14.0, vx=2.1, vy=11.0, lane="crossing")], limit=11.0, left=True,
                   right=False)
    behind.extras["path_conflicts"] = {"v3": {"t_s": 1.9}}
    f = facts_from_frame(behind)
    assert [o.position for o in f.conflicts()] == ["behind"] and f.nearest_conflict() is None
    assert "passing close to ego in 1.9 s" in describe_facts(f, random.Random(0))
    assert decide(f).rule_id == "below_limit"
    ahead = frame(7.8, [car("v3", 12.0, y=-14.0, vx=2.1, vy=11.0, lane="crossing")], limit=11.0, left=True, right=False)
    ahead.extras["path_conflicts"] = {"v3": {"t_s": 1.9}}
    assert decide_frame(ahead).rule_id == "yield_stop"


def test_a_lead_braking_too_hard_to_stop_behind_is_passed():
    # merge-3434-00033, frame 5: 20 m behind a lead at 16.4 m/s braking at 6 m/s², the ego at 24.4 m/s; stopping
    # behind it needs 7.4 m/s². The teacher decelerated (DC gives about 5.6 m/s²) and hit it four frames later;
    # the replay avoids the crash with LCR there.
    f = frame(24.4, [car("b", 24.9, vx=16.4, lane="ego_lane")], limit=29.0, left=False, right=True)
    f.extras["object_acceleration_mps2"] = {"b": -6.0}
    facts = facts_from_frame(f)
    assert facts.lead_braking_mps2 == 6.0 and facts.lead_stop_need_mps2 == 7.4
    d = decide(facts, reasoning="stepwise")
    assert (d.action, d.rule_id) == ("LCR", "evade_braking_right")
    assert "needs 7.4 m/s², 5 m/s² or more" in d.reasoning
    desc = describe_facts(facts, random.Random(0))
    assert "braking at 6.0 m/s², stopping 2 m behind where it stops needs 7.4 m/s²" in desc
    # the lane-change hold does not keep it from passing (a keep-right LCR would be held 1 s after an LCL)
    held = decide(facts, manoeuvre=Manoeuvre(last_lane_change=-1, since_lane_change_s=1.0))
    assert held.rule_id == "evade_braking_right"
    # braking that stopping behind copes with, or no free lane: the headway row brakes
    f.extras["object_acceleration_mps2"] = {"b": -3.0}  # needs 24.4² / 2(20 + 16.4² / 6 - 2) = 4.7 m/s²
    assert decide_frame(f).rule_id == "headway"
    f.extras["object_acceleration_mps2"] = {"b": -6.0}
    f.extras["adjacent_lanes"] = {"left": False, "right": False}
    assert decide_frame(f).rule_id == "headway"
    # comfortable braking is not stated, and a log without accelerations states none
    f.extras["object_acceleration_mps2"] = {"b": -2.0}
    assert "braking at" not in describe_facts(facts_from_frame(f), random.Random(0))
    del f.extras["object_acceleration_mps2"]
    assert facts_from_frame(f).lead_braking_mps2 is None
