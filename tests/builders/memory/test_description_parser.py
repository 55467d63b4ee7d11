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
