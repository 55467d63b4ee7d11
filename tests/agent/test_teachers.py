import pytest

from workbench.agent.teachers import (
    AnalyticTeacher,
    AnalyticTeacherConfig,
    Teacher,
    TeachRequest,
    TeachResult,
    get_teacher,
)
from workbench.agent.vocabulary import TRAFFIC_RULES
from workbench.errors import ConfigError
from workbench.logs.schema import Box3D, Object


def obj(tid, cat, x, y=0.0, v=(0.0, 0.0), attrs=(), lane=None):
    return Object(tid, cat, Box3D((x, y, 0.8), (4.5, 1.9, 1.5)), velocity=v, attributes=list(attrs), lane_relation=lane)


def req(objects=(), speed=10.0, command="LANE_FOLLOW", expert=None, limit=None):
    return TeachRequest(id="r", description="d", ego_text="e", objects=list(objects), expert_decision=expert,
                        speed_mps=speed, command=command, speed_limit_mps=limit)


T = AnalyticTeacher()


def legacy(r):
    """The older priority chain (``AnalyticTeacher.decide`` + ``explain``), which still picks the rule an expert
    label is explained by (``teacher_mode=explain_expert``); without an expert label the teacher now decides by
    the rule table (tests/agent/test_rules.py)."""
    decision, rule, o = T.decide(r)
    return TeachResult(T.explain(r, decision, rule, o), decision, rule=rule)


@pytest.mark.parametrize("objects,speed,command,expected,rule", [
    ([obj("tl", "traffic_light", 10, 4, attrs=["traffic_light.red"])], 8.0, "LANE_FOLLOW", "STOP", "red_light"),
    ([obj("tl", "traffic_light", 30, 4, attrs=["traffic_light.red"])], 8.0, "LANE_FOLLOW", "DC", "red_light"),
    ([obj("tl", "traffic_light", 30, 4, attrs=["traffic_light.green"])], 13.0, "LANE_FOLLOW", "IDLE", "keep_lane"),
    ([obj("s", "stop_sign", 9, 3)], 6.0, "LANE_FOLLOW", "STOP", "stop_sign"),
    ([obj("p", "pedestrian", 8, 0.5)], 6.0, "LANE_FOLLOW", "STOP", "yield_pedestrian"),
    ([obj("p", "pedestrian", 25, 1.0)], 6.0, "LANE_FOLLOW", "DC", "yield_pedestrian"),
    ([obj("p", "pedestrian", 8, 6.0)], 13.0, "LANE_FOLLOW", "IDLE", "keep_lane"),  # on the pavement
    ([obj("c", "car", 15, 0, v=(10, 0))], 10.0, "LANE_FOLLOW", "DC", "safe_gap"),  # 1.3 s headway
    ([obj("c", "car", 40, 0, v=(10, 0))], 13.0, "LANE_FOLLOW", "IDLE", "keep_lane"),  # 2.9 s headway
    ([obj("c", "car", 6, 0, v=(0, 0))], 2.0, "LANE_FOLLOW", "STOP", "safe_gap"),  # stopped, 3.75 m gap
    ([obj("c", "car", 15, 3.5, v=(10, 0))], 10.0, "LANE_FOLLOW", "AC", "speed_limit"),  # other lane, slow ego
    ([], 5.0, "LANE_FOLLOW", "AC", "speed_limit"),
    ([], 16.0, "LANE_FOLLOW", "DC", "speed_limit"),
    ([], 13.0, "CHANGE_LANE_LEFT", "LCL", "safe_lane_change"),
    ([obj("c", "car", 2, 3.5, v=(10, 0))], 13.0, "CHANGE_LANE_LEFT", "DC", "safe_lane_change"),
    ([obj("c", "car", 2, 3.5, v=(10, 0))], 13.0, "CHANGE_LANE_RIGHT", "LCR", "safe_lane_change"),
])
def test_analytic_decisions(objects, speed, command, expected, rule):
    res = legacy(req(objects, speed, command))
    assert (res.decision, res.rule) == (expected, rule)
    assert not res.failed
    assert TRAFFIC_RULES[rule] in res.reasoning and f"({expected})" in res.reasoning


def test_lane_relation_wins_over_geometry():
    far_left = obj("c", "car", 10, 3.0, v=(5, 0), lane="ego_lane")
    assert legacy(req([far_left])).decision == "DC"


def test_expert_decision_is_kept_and_explained():
    red = obj("tl", "traffic_light", 30, 4, attrs=["traffic_light.red"])
    res = T.teach([req([red], 8.0, expert="STOP")])[0]
    assert res.decision == "STOP" and res.rule == "red_light" and "red traffic light 30 m" in res.reasoning
    res = T.teach([req([], 5.0, expert="IDLE")])[0]
    assert res.decision == "IDLE" and res.rule == "keep_lane"
    res = T.teach([req([obj("c", "car", 30, 0, v=(5, 0))], 12.0, expert="LCL")])[0]
    assert res.rule == "safe_lane_change" and "pass a car 30 m ahead" in res.reasoning and "left lane is clear" in res.reasoning
    res = T.teach([req([obj("b", "car", 1, 3.5, v=(12, 0))], 12.0, command="CHANGE_LANE_LEFT", expert="LCL")])[0]
    assert "navigation asks" in res.reasoning and "left lane has a car" in res.reasoning
    res = T.teach([req([], 12.0, expert="DC")])[0]  # no hazard, under the limit: not blamed on the limit
    assert res.decision == "DC" and res.rule == "smooth_speed" and "ease off" in res.reasoning
    assert "keep your lane" not in res.reasoning.lower()  # a speed change is not explained by "keep lane"
    res = T.teach([req([obj("b", "car", 2, -3.5, v=(12, 0))], 12.0, expert="DC")])[0]
    assert res.rule == "safe_gap" and "car 4 m ahead on the right" in res.reasoning
    bad = T.teach([req([], 5.0, expert="JUMP")])[0]
    assert bad.failed and bad.decision is None and "JUMP" in bad.error


def test_batch_order_and_protocol():
    out = T.teach([req([], 5.0, limit=13.9), req([], 16.0, limit=13.9), req([], 13.0, "CHANGE_LANE_RIGHT", limit=13.9)])
    # Without an expert label the rule table decides; the right lane of a bare request is not known to exist.
    assert [r.decision for r in out] == ["AC", "DC", "IDLE"]
    assert [r.rule_id for r in out] == ["below_limit", "over_limit", "route_wait"]
    assert all(isinstance(r, TeachResult) for r in out)
    assert isinstance(T, Teacher)


def test_registry():
    assert isinstance(get_teacher("analytic"), AnalyticTeacher)
    t = get_teacher("analytic", {"default_speed_limit_mps": 30.0})
    assert t.cfg == AnalyticTeacherConfig(default_speed_limit_mps=30.0)
    assert legacy(req([], 16.0)).decision == "DC" and t.decide(req([], 16.0))[0] == "AC"
    with pytest.raises(ConfigError, match="unknown teacher"):
        get_teacher("oracle")
    with pytest.raises(ConfigError):
        get_teacher("analytic", {"no_such": 1})


def test_crossing_vehicle_is_yielded_to():
    near = obj("x", "car", 9, 2.0, v=(0.0, -8.0), lane="crossing")
    res = legacy(req([near], 8.0))
    assert (res.decision, res.rule) == ("STOP", "yield_crossing") and "crossing my path" in res.reasoning
    res = legacy(req([obj("x", "car", 20, 5.0, v=(0.0, -8.0), lane="crossing")], 8.0))
    assert (res.decision, res.rule) == ("DC", "yield_crossing")
    # Farther than yield_distance_m (25 m) it does not matter yet.
    assert legacy(req([obj("x", "car", 35, 8.0, lane="crossing")], 8.0)).rule == "speed_limit"
    # An expert STOP with a crossing car is explained by the crossing car, not by a keep-lane rule.
    res = T.teach([req([obj("x", "car", 19, -3.0, v=(0.0, 6.0), lane="crossing")], 7.0, expert="STOP")])[0]
    assert res.rule == "yield_crossing" and TRAFFIC_RULES["yield_crossing"] in res.reasoning


def test_speed_limit_reasoning_is_honest():
    # Unknown limit: the assumed one is named as an assumption, never as a fact.
    res = legacy(req([], 16.0))
    assert res.decision == "DC" and "No speed limit is known; I assume 13.9 m/s." in res.reasoning
    res = legacy(req([], 16.0, limit=20.0))
    assert res.decision == "AC" and "The speed limit is 20.0 m/s." in res.reasoning
    # An expert AC above the (assumed) limit is not justified by the limit.
    res = T.teach([req([], 18.0, expert="AC")])[0]
    assert res.decision == "AC" and res.rule == "smooth_speed" and "speed limit" not in res.reasoning
    assert T.teach([req([], 8.0, expert="AC")])[0].rule == "speed_limit"


def test_pedestrian_about_to_enter_the_path():
    # 3 m right of the lane centre, walking left at 1.2 m/s: in the lane in about 1 s -> yield.
    res = legacy(req([obj("p", "pedestrian", 10, -3.0, v=(0.0, 1.2))], 6.0))
    assert (res.decision, res.rule) == ("STOP", "yield_pedestrian")
    # The same pedestrian walking away (or standing) is no hazard.
    for v in ((0.0, -1.2), (0.0, 0.0)):
        assert legacy(req([obj("p", "pedestrian", 10, -3.0, v=v)], 6.0)).rule != "yield_pedestrian"
    # Far to the side and slow: not within 3 s.
    assert legacy(req([obj("p", "pedestrian", 10, -8.0, v=(0.0, 1.0))], 6.0)).rule != "yield_pedestrian"


def test_expert_braking_for_a_far_crossing_vehicle_is_explained_by_it():
    res = T.teach([req([obj("x", "car", 28, 6.0, v=(0.0, -8.0), lane="crossing")], 8.4, expert="STOP")])[0]
    assert res.rule == "yield_crossing" and "car 29 m ahead on the left, crossing my path" in res.reasoning
