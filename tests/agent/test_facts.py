import math
import random

import pytest

from workbench.agent.facts import facts_from_frame, stop_need
from workbench.agent.facts_text import describe_facts
from workbench.agent.facts_vector import FACT_FEATURES, facts_vector
from workbench.agent.rules import decide
from workbench.logs.schema import Box3D, Ego, Frame, Object


def car(tid, x, y=0.0, vx=0.0, vy=0.0, lane=None, attrs=(), cat="car", length=5.0):
    return Object(tid, cat, Box3D((x, y, 0.75), (length, 2.0, 1.5)), velocity=(vx, vy), attributes=list(attrs),
                  lane_relation=lane)


def frame(v, objects=(), limit=25.0, command="LANE_FOLLOW", **extras):
    ex = {"speed_limit_mps": limit} if limit is not None else {}
    ex.update(extras)
    return Frame("e", 0, 0, ego=Ego(speed=v, velocity=(v, 0.0)), command=command, objects=list(objects), extras=ex)


def test_lead_gap_closing_time_gap_and_ttc():
    f = facts_from_frame(frame(20.0, [car("a", 30.0, vx=15.0, lane="ego_lane"), car("b", 50.0, vx=15.0, lane="ego_lane")]))
    lead = f.lead
    # Stored as D states them: the gap 30 - 2.5 - 2.4 = 25.1 m in whole metres, TTC from it to 0.1 s.
    assert lead.track_id == "a" and lead.gap_m == 25.0
    assert lead.closing_mps == pytest.approx(5.0) and lead.ttc_s == 5.0
    assert f.obstacle is None and f.stop_need_mps2 is None
    assert f.stopping_distance_m == 33.0  # 20² / 12 = 33.3 m
    d = describe_facts(f, random.Random(0))
    assert ("a car 25 m ahead in the ego lane, at 15.0 m/s, 10.0 m/s below the speed limit, closing at 5.0 m/s (time gap "
            "1.2 s, time to collision 5.0 s)") in d
    assert "ego stops within 33 m" in d and "the speed limit is 25.0 m/s" in d


def test_stopped_and_crashed_vehicles():
    # No attribute, but standing still in the ego lane: stopped; the crashed one carries the simulator's mark.
    f = facts_from_frame(frame(10.0, [car("s", 20.0, lane="ego_lane"),
                                      car("c", 15.0, y=-4.0, lane="right_lane", attrs=["vehicle.crashed"])]))
    assert f.obstacle is f.lead and f.obstacle.stopped and not f.obstacle.crashed
    assert f.stop_need_mps2 == 3.8  # 10² / (2 (15 - 2)) with the 15 m gap D states
    assert [o.track_id for o in f.stationary] == ["c", "s"]
    assert f.right.ahead.crashed and not f.right.free
    d = describe_facts(f, random.Random(1))
    assert "a stopped car 15 m ahead in the ego lane" in d and "a crashed car 10 m ahead in the right lane" in d
    assert "needs 3.8 m/s² (braking limit 6.0 m/s²)" in d
    assert stop_need(10.0, 2.0, 2.0) == math.inf and stop_need(0.0, 1.0, 2.0) == 0.0


def test_adjacent_lane_existence_and_gap_acceptance():
    base = [car("l", 40.0, y=3.5, vx=20.0, lane="left_lane")]
    f = facts_from_frame(frame(20.0, base))
    assert f.left.exists and f.left.free and f.right.exists is None and not f.right.free
    assert "Right lane: not known to exist." in describe_facts(f, random.Random(0))
    f = facts_from_frame(frame(20.0, [], adjacent_lanes={"left": False, "right": True}))
    assert f.left.exists is False and f.right.free and "Left lane: none (ego is in the leftmost lane)." in \
        describe_facts(f, random.Random(0))
    assert facts_from_frame(frame(20.0, [], lane_id=2)).left.exists is True
    assert facts_from_frame(frame(20.0, [], lane_id=0)).left.exists is None
    # Beside: blocked. A fast follower 10 m back closing at 8 m/s (reaches in 1.3 s < 4 s): blocked.
    assert not facts_from_frame(frame(20.0, [car("b", 1.0, y=3.5, vx=20.0, lane="left_lane")])).left.free
    f = facts_from_frame(frame(20.0, [car("r", -15.0, y=3.5, vx=28.0, lane="left_lane")]))
    assert f.left.behind.gap_m == 10.0 and f.left.behind.closing_mps == pytest.approx(8.0)
    assert not f.left.free and "the gap behind" in f.left.blocked_by
    # A slow car 30 m ahead in the target lane: gap 25 m >= 20 m but reached in 25/8 = 3.1 s < 4 s.
    assert not facts_from_frame(frame(20.0, [car("a", 30.0, y=3.5, vx=12.0, lane="left_lane")])).left.free
    assert facts_from_frame(frame(20.0, [car("a", 30.0, y=3.5, vx=19.0, lane="left_lane")])).left.free


def test_crossing_conflict_and_traffic_control():
    crosser = car("x", 20.0, y=10.0, vy=-5.0, lane="crossing")  # reaches the path as ego does
    f = facts_from_frame(frame(10.0, [crosser], limit=12.0))
    assert f.crossing[0].conflict_ttc_s == pytest.approx(2.0, abs=0.05)
    assert "crossing ego's path from the left at 5.0 m/s, passing close to ego in 2.0 s" in describe_facts(f, random.Random(0))
    light = Object("tl", "traffic_light", Box3D((30.0, 4.0, 5.0), (0.5, 0.5, 1.0)), attributes=["traffic_light.red"])
    f = facts_from_frame(frame(10.0, [light]))
    assert f.light.state == "red" and f.light.distance_m == 28.0 and f.light.stop_need_mps2 == 1.9
    assert "Traffic control: a red traffic light, 28 m ahead, stopping 2 m short of it needs 1.9 m/s²." in \
        describe_facts(f, random.Random(0))
    sign = Object("s", "stop_sign", Box3D((12.0, 3.0, 1.0), (0.5, 0.5, 2.0)))
    assert facts_from_frame(frame(10.0, [sign])).light.state == "stop"


def test_description_never_states_the_manoeuvre_and_is_seeded():
    f = facts_from_frame(frame(20.0, [car("a", 30.0, vx=12.0, lane="ego_lane")], adjacent_lanes={"left": True}))
    texts = {describe_facts(f, random.Random(s)) for s in range(20)}
    assert len(texts) > 1 and describe_facts(f, random.Random(3)) == describe_facts(f, random.Random(3))
    for t in texts:
        assert "changing" not in t and "overtak" not in t and "change to" not in t
    f = facts_from_frame(frame(20.0, [], command="CHANGE_LANE_RIGHT"))
    assert "Navigation: change to the right lane." in describe_facts(f, random.Random(0))  # the route's instruction


def test_description_ends_with_the_ego_lane_ahead():
    # The lead sentence (then an obstacle beyond it) closes D, after the lanes and the traffic, for every wording.
    f = facts_from_frame(frame(20.0, [car("a", 30.0, vx=15.0, lane="ego_lane"), car("l", 40.0, y=3.5, vx=20.0,
                                                                                   lane="left_lane")]))
    for seed in range(6):
        d = describe_facts(f, random.Random(seed))
        tail = d[d.index("ead vehicle"):]
        assert tail.endswith("(time gap 1.2 s, time to collision 5.0 s).") and "Left lane" not in tail
        assert d.index("Left lane: ") < d.index("Right lane: ") < d.index("ead vehicle") and "oncoming traffic." in d
    f = facts_from_frame(frame(20.0, [car("a", 30.0, vx=15.0, lane="ego_lane"), car("s", 50.0, lane="ego_lane")]))
    d = describe_facts(f, random.Random(0))
    assert d.index("ead vehicle") < d.index("Farther ahead, ") and d.endswith("(braking limit 6.0 m/s²).")
    assert describe_facts(facts_from_frame(frame(20.0, [])), random.Random(0)).endswith(" within range.")


def test_description_states_speeds_against_the_limit_and_the_lead_as_one_number():
    # Overtaking weighs the lead against the limit and the other lane's vehicle ahead against the lead: D states
    # each difference, from the same rounded speeds it prints, so no rule needs a subtraction across sentences.
    f = facts_from_frame(frame(20.0, [car("a", 30.0, vx=15.0, lane="ego_lane"),
                                      car("l", 60.0, y=3.5, vx=17.5, lane="left_lane")], limit=25.0))
    d = describe_facts(f, random.Random(0))
    assert "in the ego lane, at 15.0 m/s, 10.0 m/s below the speed limit, closing at 5.0 m/s" in d
    assert "in the left lane at 17.5 m/s, 2.5 m/s faster than the lead (" in d
    no_lead = facts_from_frame(frame(20.0, [car("l", 60.0, y=3.5, vx=26.0, lane="left_lane")], limit=25.0))
    assert "at 26.0 m/s, 1.0 m/s above the speed limit (" in describe_facts(no_lead, random.Random(0))
    at = facts_from_frame(frame(20.0, [car("a", 30.0, vx=25.0, lane="ego_lane")], limit=25.0))
    assert "at 25.0 m/s, at the speed limit, " in describe_facts(at, random.Random(0))
    unknown = facts_from_frame(frame(20.0, [car("a", 30.0, vx=15.0, lane="ego_lane")], limit=None))
    assert "speed limit," not in describe_facts(unknown, random.Random(0))


def test_crossing_traffic_is_stated_against_the_stopping_time():
    # yield_stop stops only when ego can stop before the conflict: D says by how much it can (after) or cannot
    # (before), the difference of the two times it states.
    seen = set()
    for v in (6.0, 12.0):
        f = facts_from_frame(frame(v, [car("x", 14.0, y=6.0, vy=-4.3, lane="crossing")], limit=15.0))
        t, stop = f.crossing[0].conflict_ttc_s, f.stop_time_s
        word = "after" if t > stop else "before"
        d = describe_facts(f, random.Random(0))
        assert f"passing close to ego in {t:.1f} s, {abs(round(t, 1) - round(stop, 1)):.1f} s {word} ego could stop" in d
        seen.add(word)
    assert seen == {"after", "before"}
    standing = facts_from_frame(frame(0.0, [car("x", 8.0, y=12.0, vx=-2.0, vy=-3.0, lane="crossing")]))
    assert "could stop" not in describe_facts(standing, random.Random(0))


def test_facts_vector_layout():
    f = facts_from_frame(frame(20.0, [car("a", 30.0, vx=15.0, lane="ego_lane")]))
    vec = facts_vector(f.to_dict())
    assert len(vec) == len(FACT_FEATURES)
    row = dict(zip(FACT_FEATURES, vec, strict=True))
    assert row["lead"] == 1.0 and row["lead_gap_m"] == 25.0 and row["cmd_LANE_FOLLOW"] == 1.0
    assert row["over_limit_mps"] == pytest.approx(-5.0) and row["obstacle"] == 0.0


def conflicts(**t_s):
    """``extras["path_conflicts"]`` as the simulator logs it: every assessed object, with its time or None."""
    return {tid: {"t_s": t, "gap_m": 0.0 if t is not None else 5.0} for tid, t in t_s.items()}


def test_crossing_and_oncoming_vehicles_level_with_the_ego_are_listed():
    # A crosser overlapping the ego's length 15 m to the left (straight-line test: closest approach in 15 / 8 =
    # 1.9 s), and an
    # oncoming car beside; a crosser 15 m behind that passes nowhere near is left out, one 3 m behind is not.
    objs = [car("x", 1.0, y=15.0, vy=-8.0, lane="crossing"), car("o", -1.0, y=4.0, vx=-8.0, lane="oncoming"),
            car("b", -20.0, y=-15.0, vy=-8.0, lane="crossing"), car("n", -8.0, y=-15.0, vy=8.0, lane="crossing")]
    f = facts_from_frame(frame(0.0, objs))
    assert [(o.track_id, o.position, o.gap_m) for o in f.crossing] == [("x", "beside", 0.0), ("n", "behind", 3.0)]
    assert f.crossing[0].conflict_ttc_s == 1.9
    assert [(o.track_id, o.position, o.conflict_ttc_s) for o in f.oncoming] == [("o", "beside", None)]
    d = describe_facts(f, random.Random(0))
    assert (f"Crossing traffic: a car beside ego crossing ego's path from the left at 8.0 m/s, 15 m to the left, "
            f"passing close to ego in {f.crossing[0].conflict_ttc_s:.1f} s; a car 3 m behind crossing ego's path "
            f"from the right at 8.0 m/s, not on a collision course.") in d
    assert "Oncoming traffic: a car beside ego oncoming at 8.0 m/s, 4 m to the left." in d


def test_the_sources_path_prediction_replaces_the_straight_line_test():
    # "c" drives a curve the straight line misses; "s" is on a straight line at the ego but the simulator's paths
    # (its route turns away) never meet; "n" was not assessed: the straight-line test still judges it.
    objs = [car("c", 20.0, y=12.0, vx=6.0, vy=0.5, lane="crossing"), car("s", 20.0, y=10.0, vy=-5.0, lane="crossing"),
            car("n", 25.0, y=-10.0, vy=4.0, lane="crossing")]
    straight = facts_from_frame(frame(10.0, objs))
    assert {o.track_id: o.conflict_ttc_s for o in straight.crossing} == {"c": None, "s": 2.0, "n": 2.5}
    f = facts_from_frame(frame(10.0, objs, path_conflicts=conflicts(c=3.2, s=None)))
    assert {o.track_id: o.conflict_ttc_s for o in f.crossing} == {"c": 3.2, "s": None, "n": 2.5}
    assert f.nearest_conflict().track_id == "n"
    # Beyond the neighbour lanes ("other") but its path meets the ego's: it is crossing traffic.
    far = car("r", 30.0, y=14.0, vx=7.0, lane="other")
    f = facts_from_frame(frame(10.0, [far], path_conflicts=conflicts(r=2.4)))
    assert [(o.track_id, o.lane, o.conflict_ttc_s) for o in f.crossing] == [("r", "crossing", 2.4)]
    assert not facts_from_frame(frame(10.0, [far], path_conflicts=conflicts(r=None))).crossing


def test_every_vehicle_that_comes_close_is_listed_and_a_close_one_behind_too():
    near = [car(f"n{i}", 10.0 + i, y=20.0, vy=-5.0, lane="crossing") for i in range(3)]
    late = car("late", 45.0, y=-20.0, vy=5.0, lane="crossing")
    behind = car("behind", -8.0, y=10.0, vx=6.0, vy=-6.0, lane="crossing")  # on the ring, about to cut in
    given = conflicts(n0=None, n1=None, n2=None, late=4.0, behind=1.5)
    f = facts_from_frame(frame(8.0, [*near, late, behind], path_conflicts=given))
    assert [o.track_id for o in f.crossing] == ["behind", "n0", "late"]  # nearest first; the closing ones kept
    assert "a car 3 m behind crossing ego's path from the left at 8.5 m/s, passing close to ego in 1.5 s" in \
        describe_facts(f, random.Random(0))


def test_lane_kinds_name_the_acceleration_oncoming_and_closed_lanes():
    accel = {"left": {"kind": "lane"}, "right": {"kind": "acceleration", "ends_m": 42.4}}
    objs = [car("a", 12.0, y=-4.0, vx=18.0, lane="right_lane"), car("o", 30.0, y=4.0, vx=-9.0, lane="oncoming")]
    f = facts_from_frame(frame(20.0, objs, adjacent_lanes={"left": True, "right": False}, lane_kinds=accel))
    assert (f.right.kind, f.right.exists, f.right.free, f.right.ends_m) == ("acceleration", True, False, 42.0)
    assert f.left.kind is None and f.left.free
    d = describe_facts(f, random.Random(0))
    assert "Right lane: a car 7 m ahead in the right lane at 18.0 m/s, 7.0 m/s below the speed limit" in d
    assert d.count("not free for a lane change (it is the acceleration lane, which ends in 42 m).") == 1
    onc = {"left": {"kind": "oncoming"}, "right": {"kind": "none"}}
    f = facts_from_frame(frame(8.0, objs, adjacent_lanes={"left": False, "right": False}, lane_kinds=onc))
    assert f.left.kind == "oncoming" and f.left.ahead.track_id == "o" and not f.left.free
    assert f.right.exists is False and f.right.kind is None
    d = describe_facts(f, random.Random(0))
    assert ("Left lane: a car 25 m ahead oncoming at 9.0 m/s, closing at 17.0 m/s; not free for a lane change (it "
            "is the oncoming lane).") in d
    assert "Right lane: none (ego is in the rightmost lane)." in d and "Oncoming traffic: a car 25 m ahead" in d
    closed = {"left": {"kind": "closed"}, "right": {"kind": "none"}}
    f = facts_from_frame(frame(20.0, [car("m", 0.0, y=4.0, vx=25.0, lane="left_lane")], lane_kinds=closed,
                               adjacent_lanes={"left": False, "right": False}))
    assert ("Left lane: a car beside ego in the left lane at 25.0 m/s; not free for a lane change (it is another "
            "road's lane, not to be entered here).") in describe_facts(f, random.Random(0))
    # Without lane kinds (nuScenes, CARLA) nothing changes.
    plain = facts_from_frame(frame(20.0, objs, adjacent_lanes={"left": True, "right": False}))
    assert plain.right.exists is False and plain.right.kind is None


def test_a_lane_change_under_way_is_a_fact_from_the_frames_own_state():
    # The simulator logs the ego's lane-change state (extras["lane_change"], the label's rule): D states it.
    f = facts_from_frame(frame(25.0, lane_change=-1))
    assert f.lane_change_under_way == -1
    d = describe_facts(f, random.Random(0))
    assert "Ego is changing lanes to the left (under way)." in d
    assert facts_from_frame(frame(25.0, lane_change=1)).lane_change_under_way == 1
    # without that state, the target lane beside the ego's lane on the same road (lane ids grow to the right)
    lanes = {"lane_index": ["0", "1", 2], "target_lane_index": ["0", "1", 3]}
    assert facts_from_frame(frame(25.0, **lanes)).lane_change_under_way == 1
    assert facts_from_frame(frame(25.0, lane_index=["0", "1", 2], target_lane_index=["1", "2", 1])).lane_change_under_way == 0
    settled = facts_from_frame(frame(25.0, lane_change=0, **lanes))  # the logged state wins over the lanes
    assert settled.lane_change_under_way == 0 and "under way" not in describe_facts(settled, random.Random(0))
    assert facts_from_frame(frame(25.0)).lane_change_under_way == 0
    row = dict(zip(FACT_FEATURES, facts_vector(f.to_dict()), strict=True))
    assert row["lane_change_under_way"] == -1.0


def test_a_neighbour_lane_vehicle_leaving_its_lane_across_the_ego_path_comes_close():
    # A ring car beside the ego in the inner (left) lane heads for the exit across the ego's lane: the simulator
    # predicts the conflict; D states it in the lane sentence and the yield rules see it. Without a prediction
    # (another source) a neighbour lane's vehicle is not judged by a straight line.
    ring = car("r", -1.0, y=4.0, vx=10.0, vy=-1.0, lane="left_lane")
    f = facts_from_frame(frame(1.6, [ring], limit=8.0, adjacent_lanes={"left": True, "right": False},
                               path_conflicts=conflicts(r=1.0)))
    assert f.left.beside.conflict_ttc_s == 1.0 and f.nearest_conflict() is f.left.beside
    assert not f.left.free
    assert "Left lane: a car beside ego in the left lane at 10.0 m/s, passing close to ego in 1.0 s, 0.7 s after " \
           "ego could stop; not free for a lane change" in describe_facts(f, random.Random(0))
    plain = facts_from_frame(frame(1.6, [ring], limit=8.0, adjacent_lanes={"left": True, "right": False}))
    assert plain.left.beside.conflict_ttc_s is None and plain.nearest_conflict() is None
    # beside a lane that is not there (a ring's entry lane), a car whose path meets the ego's is crossing traffic
    entry = car("e", 4.5, y=-1.5, vx=13.6, vy=11.6, lane="right_lane")
    f = facts_from_frame(frame(9.1, [entry], limit=10.5, adjacent_lanes={"left": True, "right": False},
                               path_conflicts=conflicts(e=0.0)))
    assert [(o.track_id, o.lane, o.conflict_ttc_s) for o in f.crossing] == [("e", "crossing", 0.0)]
    assert "Right lane: none (ego is in the rightmost lane)." in describe_facts(f, random.Random(0))


def test_a_follower_closing_in_from_behind_in_the_ego_lane_is_stated():
    # The ego at 2.5 m/s; a car 14.7 m behind (bumper gap 14.7 - 2.5 - 2.4 = 9.8 m) at 6.0 m/s: it reaches the
    # ego in 10 / 3.5 = 2.9 s, within the 5 s horizon.
    f = facts_from_frame(frame(2.5, [car("f", -14.7, vx=6.0, lane="ego_lane")], limit=6.4))
    o = f.follower
    assert (o.track_id, o.gap_m, o.speed_mps, o.closing_mps, o.ttc_s) == ("f", 10.0, 6.0, 3.5, 2.9)
    d = describe_facts(f, random.Random(0))
    assert "Behind: a car 10 m behind in the ego lane at 6.0 m/s, closing at 3.5 m/s (time to collision 2.9 s)." in d
    assert ("follower", o) in f.named()
    # Inside its own 2 s headway (25 m < 2 x 21 m/s) though reaching the ego only in 25 s: stated too.
    tail = facts_from_frame(frame(20.0, [car("t", -29.9, vx=21.0, lane="ego_lane")])).follower
    assert (tail.gap_m, tail.ttc_s) == (25.0, 25.0)
    # Closing slowly from beyond its headway, pulling away, in the neighbour lane, or a queue creeping up 1 m
    # behind a standing ego at 0.3 m/s (stopped; it reaches the ego in 3.3 s): not stated.
    for v, behind in ((10.0, car("s", -29.9, vx=10.5, lane="ego_lane")), (2.5, car("p", -10.0, vx=1.0, lane="ego_lane")),
                      (2.5, car("n", -10.0, y=3.5, vx=6.0, lane="left_lane")),
                      (0.0, car("q", -5.9, vx=0.3, lane="ego_lane"))):
        f = facts_from_frame(frame(v, [behind]))
        assert f.follower is None and "Behind:" not in describe_facts(f, random.Random(0)), behind.track_id
    assert [o.track_id for o in f.stationary] == ["q"]  # the creeping queue is a stationary vehicle


def test_the_main_road_beside_the_on_ramp_is_named_merging_traffic():
    # The ego on the on-ramp at 17.9 m/s (its lane joins the main road on the left, no neighbour lane); a car
    # 14.7 m ahead and 14.5 m to the left (bumper gap 10 m) on the main road at 17.6 m/s, one 14.5 m behind and
    # 10.5 m to the left, one 60 m ahead (beyond 30 m) and one to the right: only the first two are merging traffic.
    objs = [car("v1", 14.7, y=14.5, vx=17.6, lane="other"), car("v5", -14.5, y=10.5, vx=17.0, lane="other"),
            car("far", 65.0, y=10.5, vx=17.0, lane="other"), car("r", 5.0, y=-12.0, vx=17.0, lane="other")]
    ramp = {"adjacent_lanes": {"left": False, "right": False}, "merge_side": "left"}
    f = facts_from_frame(frame(17.9, objs, limit=22.6, **ramp))
    assert f.merge_side == "left" and f.left.exists is False
    assert [(o.track_id, o.lane, o.position, o.gap_m) for o in f.merging] == [
        ("v1", "main_road", "ahead", 10.0), ("v5", "main_road", "behind", 10.0)]
    d = describe_facts(f, random.Random(0))
    assert ("Left lane: none (ego is in the leftmost lane). Right lane: none (ego is in the rightmost lane). Merging "
            "traffic (ego's lane joins the main road on the left): a car 10 m ahead on the main road at 17.6 m/s, "
            "14 m to the left, closing at 0.3 m/s; a car 10 m behind on the main road at 17.0 m/s, 10 m to the left, "
            "pulling away at 0.9 m/s.") in d
    assert [r for r, o in f.named() if o.track_id in ("v1", "v5")] == ["merging", "merging"]
    # In the acceleration lane the main road's right lane is the ego's left lane: its car stays there, the car two
    # lanes over is merging traffic. Off the ramp nothing is.
    acc = [car("l", 10.0, y=4.0, vx=20.0, lane="left_lane"), car("x", 5.0, y=8.0, vx=20.0, lane="other")]
    f = facts_from_frame(frame(20.0, acc, adjacent_lanes={"left": True, "right": False}, merge_side="left"))
    assert f.left.ahead.track_id == "l" and [o.track_id for o in f.merging] == ["x"]
    f = facts_from_frame(frame(17.9, objs, limit=22.6, adjacent_lanes={"left": False, "right": False}))
    assert f.merging == [] and "Merging" not in describe_facts(f, random.Random(0))
    empty = facts_from_frame(frame(17.9, [], **ramp))
    assert "Merging traffic (ego's lane joins the main road on the left): no vehicle within range." in \
        describe_facts(empty, random.Random(0))


def test_a_vehicle_two_lanes_over_level_with_the_ego_blocks_the_lane_between():
    # dilu-61-00067 frame 1: the ego at 22.2 m/s in the rightmost of 4 lanes overtakes left while a car 7.6 m
    # ahead and 6.2 m to the left (bumper gap 2.7 m) moves from the lane beyond into the same lane; they collide.
    road = {"lane_id": 3, "lane_count": 4}
    v0 = car("v0", 7.6, y=6.2, vx=18.1, vy=-4.4, lane="other")
    f = facts_from_frame(frame(22.2, [v0], limit=22.3, **road))
    assert f.left.beyond is not None and (f.left.beyond.track_id, f.left.beyond.lane, f.left.beyond.gap_m) == (
        "v0", "left_beyond", 3.0)
    assert not f.left.free and f.left.blocked_by == "a car 3 m ahead two lanes to the left may move into it too"
    d = describe_facts(f, random.Random(0))  # 18.6 m/s: its speed, 18.1 forward and 4.4 to the side
    assert ("Left lane: a car 3 m ahead two lanes to the left at 18.6 m/s; not free for a lane change (a car 3 m "
            "ahead two lanes to the left may move into it too).") in d
    assert ("left_beyond", f.left.beyond) in f.named()
    # Not level (30 m ahead: beyond the 22 m front gap), no lane beyond (lane 1 of 4 on the left), a stopped car,
    # or no lane index to tell the lane beyond exists: the lane is free.
    for v, objs, extras in ((22.2, [car("far", 35.0, y=8.0, vx=20.0, lane="other")], road),
                            (22.2, [car("x", 7.6, y=8.0, vx=20.0, lane="other")], {"lane_id": 1, "lane_count": 4}),
                            (22.2, [car("s", 7.6, y=8.0, lane="other")], road),
                            (22.2, [car("x", 7.6, y=8.0, vx=20.0, lane="other")], {})):
        f = facts_from_frame(frame(v, objs, adjacent_lanes={"left": True, "right": False}, **extras))
        assert f.left.beyond is None and f.left.free, objs[0].track_id
    # Behind within the 8 m gap, and on the right: blocked; the lane's own vehicles come first in the reason.
    f = facts_from_frame(frame(20.0, [car("b", -9.0, y=-8.0, vx=22.0, lane="other")], lane_id=0, lane_count=4))
    assert f.right.beyond.track_id == "b" and f.right.beyond.position == "behind" and not f.right.free
    # A lane not free already (a car beside in it): the lane beyond is not weighed, and D does not name it.
    f = facts_from_frame(frame(20.0, [car("b", 1.0, y=-8.0, vx=20.0, lane="other"),
                                      car("n", 2.0, y=-4.0, vx=20.0, lane="right_lane")], lane_id=0, lane_count=4))
    assert f.right.beyond is None and f.right.blocked_by == f.right.beside.phrase()
    assert "two lanes" not in describe_facts(f, random.Random(0))


def test_a_stationary_vehicle_the_ego_path_runs_into_is_stated_and_yielded_to():
    # roundabout-61-00070 frame 27: at 3.7 m/s past two wrecks of the ring's right lane; the farther one juts
    # into the ego's path (the source's prediction: close in 1.1 s). D named it only as "Also stationary" and
    # the table accelerated into it.
    from workbench.agent.rules import decide

    wrecks = [car("w", 7.9, y=-2.5, lane="right_lane", attrs=["vehicle.crashed"]),
              car("v0", 9.9, y=0.0, lane="right_lane", attrs=["vehicle.crashed"])]
    f = facts_from_frame(frame(3.7, wrecks, limit=9.3, path_conflicts={"v0": {"t_s": 1.1}, "w": {"t_s": None}},
                               adjacent_lanes={"left": False, "right": True}))
    assert f.right.ahead.track_id == "w" and [o.track_id for o in f.conflicts()] == ["v0"]
    d = describe_facts(f, random.Random(0))
    assert "Also stationary: a crashed car 5 m ahead in the right lane, passing close to ego in 1.1 s" in d
    assert decide(f).action == "STOP"
    f = facts_from_frame(frame(3.7, wrecks, limit=9.3, path_conflicts={"v0": {"t_s": None}, "w": {"t_s": None}},
                               adjacent_lanes={"left": False, "right": True}))
    assert f.conflicts() == [] and decide(f).action == "AC"


def test_the_vectors_conflict_is_the_one_the_yield_rows_weigh():
    # a wreck jutting into the path (stationary, close in 1.1 s) and a ring car closing from behind (0.5 s)
    objs = [car("w", 9.9, y=0.0, lane="right_lane", attrs=["vehicle.crashed"]),
            car("b", -8.5, y=-14.0, vx=2.1, vy=11.0, lane="crossing")]
    for keep, want in ((["w", "b"], 1.1), (["b"], 999.0)):
        f = facts_from_frame(frame(3.7, [o for o in objs if o.track_id in keep], limit=9.3,
                                   path_conflicts={"w": {"t_s": 1.1}, "b": {"t_s": 0.5}},
                                   adjacent_lanes={"left": False, "right": True}))
        row = dict(zip(FACT_FEATURES, facts_vector(f.to_dict()), strict=True))
        nearest = f.nearest_conflict()
        assert row["conflict_s"] == want == (nearest.conflict_ttc_s if nearest else 999.0), keep


def test_in_the_acceleration_lane_a_main_road_car_moving_into_the_lane_ahead_blocks_the_merge():
    # merge-8080-00029 frame 27: the ego at 17.9 m/s in the acceleration lane (lane 2 of 3, merging left) is told to
    # change left; a main-road car 5.6 m ahead and 6.1 m to the left moves right (4.3 m/s) into that same lane. The
    # teacher changed lanes into it and they collided. The lane beyond counts on the merge too.
    road = {"lane_id": 2, "lane_count": 3, "adjacent_lanes": {"left": True, "right": False}, "merge_side": "left",
            "lane_kinds": {"left": {"kind": "lane", "ends_m": None}, "right": {"kind": "none", "ends_m": None}}}
    cut = car("v1", 5.6, y=6.1, vx=15.4, vy=-4.3, lane="other")
    ahead = car("v0", 30.4, y=7.5, vx=16.7, vy=1.0, lane="other")
    f = facts_from_frame(frame(17.9, [cut, ahead], limit=29.7, command="CHANGE_LANE_LEFT", **road))
    assert not f.left.free and f.left.beyond is not None and f.left.beyond.track_id == "v1"
    assert [o.track_id for o in f.merging] == ["v0"]  # the car two lanes over is stated once, as the lane beyond
    assert decide(f).action != "LCL"
    # Without it the merge goes ahead.
    f = facts_from_frame(frame(17.9, [ahead], limit=29.7, command="CHANGE_LANE_LEFT", **road))
    assert f.left.free and decide(f).action == "LCL"
