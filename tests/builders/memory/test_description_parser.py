"""D's text reads back into the facts it was rendered from: re-rendered it is the same text, and the rule table
decides the same on it."""

from __future__ import annotations

import math
import random

import pytest

from workbench.agent.facts import facts_from_frame
from workbench.agent.facts_text import describe_facts
from workbench.agent.rules import decide
from workbench.builders.memory.description_parser import DescriptionParseError, parse_description
from workbench.logs.schema import Box3D, Ego, Frame, Object
from workbench.testing.drive_logs import synthetic_episode


def test_a_hand_written_d():
    d = ("Navigation: change to the left lane. The ego vehicle's speed is 12.0 m/s and the speed limit is 14.0 m/s. "
         "Braking at the 6.0 m/s² limit, ego stops within 12 m in 2.0 s. Left lane: a car 20 m ahead in the left "
         "lane at 13.0 m/s, 13.0 m/s faster than the lead (1.7 s away), pulling away at 1.0 m/s; a truck 6 m behind "
         "in the left lane at 14.0 m/s, closing at 2.0 m/s; not free for a lane change (the gap behind is under 8 m "
         "or closes within 4.0 s). Right lane: not known to exist. Crossing traffic: a cyclist 14 m ahead crossing "
         "ego's path from the right at 4.0 m/s, passing close to ego in 3.1 s, 1.1 s after ego could stop. "
         "Traffic control: a red traffic light, 30 m ahead, stopping 2 m short of it needs 2.6 m/s². Lead vehicle: "
         "a stopped car 25 m ahead in the ego lane, at 0.0 m/s, 14.0 m/s below the speed limit, closing at 12.0 "
         "m/s (time gap 2.1 s, time to collision 2.1 s). The lead is an obstacle: a stopped car 25 m ahead in the "
         "ego lane (time gap 2.1 s); stopping 2 m short of it needs more than any car can brake (braking limit "
         "6.0 m/s²).")
    f = parse_description(d)
    assert (f.ego_speed_mps, f.speed_limit_mps, f.command) == (12.0, 14.0, "CHANGE_LANE_LEFT")
    assert f.left.exists and not f.left.free and f.right.exists is None
    assert (f.left.ahead.gap_m, f.left.ahead.closing_mps, f.left.ahead_time_gap_s) == (20.0, -1.0, 1.7)
    assert (f.left.behind.category, f.left.behind.gap_m, f.left.behind.ttc_s) == ("truck", 6.0, 3.0)
    cyc = f.crossing[0]
    assert (cyc.category, cyc.conflict_ttc_s, cyc.y_m < 0) == ("bicycle", 3.1, True)
    assert (f.light.state, f.light.distance_m, f.light.stop_need_mps2) == ("red", 30.0, 2.6)
    assert f.lead.stopped and f.obstacle is f.lead and math.isinf(f.stop_need_mps2)
    assert decide(f).rule_id == "red_light_stop"  # 2.6 m/s² >= 2: brake for the light first
    again = describe_facts(f, random.Random(0)).replace("The lead vehicle is ", "Lead vehicle: ")  # framing words
    assert again.split("Left lane")[1] == d.split("Left lane")[1]
    with pytest.raises(DescriptionParseError):
        parse_description("The road is empty and I keep going.")


@pytest.mark.parametrize("kind", ["plain", "crash", "lane_change"])
def test_round_trip_on_synthetic_frames(kind):
    ep = synthetic_episode("e", 40, seed=3, crash=kind == "crash", lane_change=kind == "lane_change")
    for fr in ep.frames:
        facts = facts_from_frame(fr)
        d = describe_facts(facts, random.Random(fr.index))
        back = parse_description(d)
        assert describe_facts(back, random.Random(fr.index)) == d, fr.index
        a, b = decide(facts), decide(back)
        assert (a.action, a.rule_id) == (b.action, b.rule_id), (fr.index, d)


def _lc_frame(v, objects=(), **extras):
    from workbench.logs.schema import Ego, Frame

    ex = {"speed_limit_mps": 25.0, "adjacent_lanes": {"left": True, "right": True}, **extras}
    return Frame("e", 0, 0, ego=Ego(speed=v, velocity=(v, 0.0)), command="LANE_FOLLOW", objects=list(objects),
                 extras=ex)


def _car(tid, x, y=0.0, vx=0.0, lane="ego_lane"):
    from workbench.logs.schema import Box3D, Object

    return Object(tid, "car", Box3D((x, y, 0.75), (5.0, 2.0, 1.5)), velocity=(vx, 0.0), lane_relation=lane)


def test_a_lane_change_under_way_reads_back_and_the_table_continues_it():
    from workbench.agent.rules import Manoeuvre

    facts = facts_from_frame(_lc_frame(22.0, lane_change=-1))  # a clear road, the right lane free
    d = describe_facts(facts, random.Random(0))
    assert "Ego is changing lanes to the left (under way)." in d
    back = parse_description(d)
    assert back.lane_change_under_way == -1 and describe_facts(back, random.Random(0)) == d
    table = decide(back)
    assert (table.action, table.rule_id) == ("LCL", "continue_left")
    assert "I am changing to the left lane and complete the change." in table.reasoning
    # what the teacher policy decides there, with its own record of the manoeuvre
    teacher = decide(facts, manoeuvre=Manoeuvre(lane_change=-1, lane_change_rule="overtake", last_lane_change=-1,
                                                since_lane_change_s=0.5))
    assert teacher.action == table.action == "LCL"
    # to the right; and with a lead the headway row brakes for, both brake (the change goes on)
    right = parse_description(describe_facts(facts_from_frame(_lc_frame(22.0, lane_change=1)), random.Random(0)))
    assert (right.lane_change_under_way, decide(right).rule_id) == (1, "continue_right")
    close = facts_from_frame(_lc_frame(22.0, [_car("l", 35.0, vx=18.0)], lane_change=-1))
    assert decide(parse_description(describe_facts(close, random.Random(0)))).rule_id == "headway"
    assert decide(close, manoeuvre=Manoeuvre(lane_change=-1)).rule_id == "headway"
    # no lane change under way: no sentence, and the table alone would turn back right (keep_right)
    plain = describe_facts(facts_from_frame(_lc_frame(22.0, lane_change=0)), random.Random(0))
    assert "under way" not in plain and parse_description(plain).lane_change_under_way == 0
    assert decide(parse_description(plain)).rule_id == "keep_right"


def test_a_neighbour_lane_conflict_reads_back():
    ring = _car("r", -1.0, y=4.0, vx=10.0, lane="left_lane")
    facts = facts_from_frame(_lc_frame(1.6, [ring], path_conflicts={"r": {"t_s": 1.0, "gap_m": 0.5}}))
    d = describe_facts(facts, random.Random(0))
    back = parse_description(d)
    assert back.left.beside.conflict_ttc_s == 1.0 and back.nearest_conflict() is back.left.beside
    assert (decide(back).action, decide(back).rule_id) == (decide(facts).action, decide(facts).rule_id) == \
        ("STOP", "yield_stop")


def _round_trip(facts):
    d = describe_facts(facts, random.Random(0))
    back = parse_description(d)
    assert describe_facts(back, random.Random(0)) == d
    a, b = decide(facts), decide(back)
    assert (a.action, a.rule_id) == (b.action, b.rule_id)
    return back


def test_a_follower_and_merging_traffic_read_back():
    # The rear-ended ego of an intersection approach: 2.5 m/s, a car 10 m behind at 6.0 m/s.
    back = _round_trip(facts_from_frame(_lc_frame(2.5, [_car("f", -14.7, vx=6.0)])))
    o = back.follower
    assert (o.lane, o.position, o.gap_m, o.speed_mps, o.closing_mps, o.ttc_s) == ("ego_lane", "behind", 10.0, 6.0,
                                                                                 3.5, 2.9)
    # The ego on the on-ramp: the main road's cars to the left, one level with it, one ahead, one behind.
    cars = [_car("v1", 14.7, y=14.5, vx=17.6, lane="other"), _car("b", 0.5, y=10.5, vx=18.0, lane="other"),
            _car("v5", -14.5, y=10.5, vx=17.0, lane="other")]
    ramp = _lc_frame(17.9, cars, adjacent_lanes={"left": False, "right": False}, merge_side="left")
    back = _round_trip(facts_from_frame(ramp))
    assert back.merge_side == "left" and back.left.exists is False
    assert [(o.lane, o.position, o.gap_m, o.y_m, o.speed_mps) for o in back.merging] == [
        ("main_road", "ahead", 10.0, 14.0, 17.6), ("main_road", "beside", 0.0, 10.0, 18.0),
        ("main_road", "behind", 10.0, 10.0, 17.0)]
    empty = _round_trip(facts_from_frame(_lc_frame(17.9, [], merge_side="left")))
    assert (empty.merge_side, empty.merging, empty.follower) == ("left", [], None)
    with pytest.raises(DescriptionParseError):
        parse_description("Navigation: follow the lane. Ego drives at 10.0 m/s; no speed limit is known. Left lane: "
                          "none (ego is in the leftmost lane). Right lane: none (ego is in the rightmost lane). "
                          "Merging traffic (ego's lane joins the main road on the left): a few cars.")


def test_decisions_follow_d_on_a_teacher_collection_with_lane_changes(tmp_path):
    """A tiny teacher collection on the highway (it overtakes): every record's S, lane changes under way included,
    follows the table from D's own text, and those records are the continuation rows."""
    import json

    from workbench.agent.memory import MemoryBank
    from workbench.agent.memory_config import MemoryConfig
    from workbench.builders.memory.bank import build_memory
    from workbench.cli import main
    from workbench.logs.spec import adhoc_spec

    sim = tmp_path / "sim"
    assert main(["collect", "--sim", "highway", "--scenario", "highway", "--episodes", "2", "--steps", "20",
                 "--seed", "1234", "--policy", "teacher", "--out", str(sim), "--image-size", "64x64",
                 "--no-progress", "--workers", "1"]) == 0
    build_memory(adhoc_spec("native", str(sim)), tmp_path / "b", MemoryConfig())
    q = json.loads((tmp_path / "b" / "stats.json").read_text())["quality"]["decisions_follow_d"]
    assert q["follows"] == 1.0 and q["unparsed"] == 0 and q["rule_agreement"] == 1.0
    under_way = [e for e in MemoryBank.load(tmp_path / "b") if "(under way)." in e.description]
    assert under_way and {e.teacher["rule_id"] for e in under_way} <= {"continue_left", "continue_right", "headway"}
    assert any(e.teacher["rule_id"].startswith("continue_") for e in under_way)


def test_a_vehicle_two_lanes_over_reads_back_and_blocks_the_lane_change():
    # The ego at 22.2 m/s overtaking a slow lead 20 m ahead, a car level with it two lanes to the left: the table
    # keeps the lane (the lane between is not free), and the parsed D decides the same.
    objs = [Object("lead", "car", Box3D((25.0, 0.0, 0.75), (5.0, 2.0, 1.5)), velocity=(18.0, 0.0),
                   lane_relation="ego_lane"),
            Object("v0", "car", Box3D((7.6, 6.2, 0.75), (5.0, 2.0, 1.5)), velocity=(18.1, -4.4), lane_relation="other")]
    fr = Frame("e", 0, 0, ego=Ego(speed=22.2, velocity=(22.2, 0.0)), command="LANE_FOLLOW", objects=objs,
               extras={"speed_limit_mps": 22.3, "lane_id": 3, "lane_count": 4,
                       "adjacent_lanes": {"left": True, "right": False}})
    facts = facts_from_frame(fr)
    parsed = parse_description(describe_facts(facts, random.Random(0)))
    assert parsed.left.beyond is not None and parsed.left.beyond.lane == "left_beyond" and parsed.left.beyond.gap_m == 3.0
    assert parsed.left.beyond.y_m > 0 and not parsed.left.free and parsed.left.ahead is None
    assert decide(parsed).action == decide(facts).action != "LCL"
    fr.objects = objs[:1]  # without it the table overtakes on the left
    assert decide(facts_from_frame(fr)).action == "LCL"


def test_a_stationary_vehicle_in_the_ego_path_reads_back_as_a_conflict():
    wrecks = [Object("w", "car", Box3D((7.9, -2.5, 0.75), (5.0, 2.0, 1.5)), attributes=["vehicle.crashed"],
                     lane_relation="right_lane"),
              Object("v0", "car", Box3D((9.9, 0.0, 0.75), (5.0, 2.0, 1.5)), attributes=["vehicle.crashed"],
                     lane_relation="right_lane")]
    fr = Frame("e", 0, 0, ego=Ego(speed=3.7, velocity=(3.7, 0.0)), command="LANE_FOLLOW", objects=wrecks,
               extras={"speed_limit_mps": 9.3, "path_conflicts": {"v0": {"t_s": 1.1}},
                       "adjacent_lanes": {"left": False, "right": True}})
    facts = facts_from_frame(fr)
    parsed = parse_description(describe_facts(facts, random.Random(0)))
    assert [(o.crashed, o.conflict_ttc_s) for o in parsed.conflicts()] == [(True, 1.1)]
    assert decide(parsed).action == decide(facts).action == "STOP"


def test_a_braking_lead_is_read_back():
    # merge-3434-00033, frame 5: the lead brakes at 6 m/s²; D states it and what stopping behind it needs
    lead = Object("b", "car", Box3D((24.9, 0.0, 0.75), (5.0, 2.0, 1.5)), velocity=(16.4, 0.0), lane_relation="ego_lane")
    f = Frame("e", 0, 0, ego=Ego(speed=24.4, velocity=(24.4, 0.0)), command="LANE_FOLLOW", objects=[lead],
              extras={"speed_limit_mps": 29.0, "adjacent_lanes": {"left": False, "right": True},
                      "object_acceleration_mps2": {"b": -6.0}})
    facts = facts_from_frame(f)
    for seed in range(3):
        parsed = parse_description(describe_facts(facts, random.Random(seed)))
        assert parsed.lead.accel_mps2 == -6.0 and parsed.lead_stop_need_mps2 == facts.lead_stop_need_mps2 == 7.4
        assert decide(parsed).rule_id == decide(facts).rule_id == "evade_braking_right"
    f.extras["object_acceleration_mps2"] = {"b": -2.0}  # not stated: read back as unknown
    assert parse_description(describe_facts(facts_from_frame(f), random.Random(0))).lead.accel_mps2 is None
