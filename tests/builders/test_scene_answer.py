"""Critical-object policy, the summary templates and the instruction answer (elaboration, reasoning rule
table, multi-frame summary) on hand-built frames: the whole text path from a frame to an answer."""

from __future__ import annotations

import random

import pytest

from workbench.agent.scene import (
    CriticalObjectPolicy,
    critical_contexts,
    lane_of,
    motion_of,
    select_critical_objects,
)
from workbench.agent.scene_text import describe_frame, render_summary
from workbench.builders.object_reasoning import drivelm_facts, reasoning
from workbench.builders.scene_answer import (
    BoxStyle,
    render_answer,
    render_elaboration,
    split_answer,
    track_kinematics,
)
from workbench.errors import ConfigError
from workbench.logs.schema import QA, Box2D, Box3D, Camera, Ego, Frame, Object

W, H = 1600, 900


def obj(tid, cat, x, y, vx=0.0, vy=0.0, attrs=(), box2d=(700, 400, 900, 560), cam="CAM_FRONT", size=(4.5, 1.9, 1.6)):
    return Object(track_id=tid, category=cat, box=Box3D((x, y, 0.8), size, 0.0), velocity=(vx, vy),
                  attributes=list(attrs), boxes_2d={cam: Box2D(box2d)} if box2d else {})


def frame(objects, speed=5.0, command="STRAIGHT", index=0, ts=0):
    cams = {c: Camera(c, f"{c}.jpg", W, H) for c in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_BACK")}
    return Frame("ep", index, ts, cameras=cams, ego=Ego(speed=speed, velocity=(speed, 0.0)), command=command,
                 objects=objects)


def test_rules_and_order():
    f = frame([
        obj("lead", "car", 20.0, 0.3, vx=5.0),  # same speed as ego: in path, no collision
        obj("stopped", "car", 9.0, -0.2),  # stationary in the ego lane, ttc = 9/5 s
        obj("light", "traffic_light", 35.0, -4.0, attrs=["traffic_light.red"], size=(0.5, 0.5, 1.0)),
        obj("ped", "pedestrian", 12.0, 3.5, vy=-1.3, size=(0.6, 0.6, 1.8)),  # on the left walking right
        obj("side", "truck", 3.0, 3.5, vx=5.0),  # left lane beside ego
        obj("far", "car", 120.0, 0.0, vx=5.0),  # too far
        obj("behind", "car", -30.0, 0.0, vx=5.0),  # behind in the ego lane: not critical
        obj("nobox", "car", 15.0, 0.0, box2d=None),  # no 2-D box in any view
    ])
    ctxs = critical_contexts(f, CriticalObjectPolicy())
    ids = [c.obj.track_id for c in ctxs]
    assert ids == ["stopped", "ped", "light", "lead", "side"]
    by = {c.obj.track_id: c for c in ctxs}
    assert by["stopped"].reasons[0] == "collision_risk" and by["stopped"].ttc_s == pytest.approx(9.0 / 5.0, rel=0.05)
    assert by["ped"].motion == "crossing_left_to_right" and "vru_near_path" in by["ped"].reasons
    assert by["light"].reasons == ["traffic_control"] and by["light"].light_state == "red"
    assert by["lead"].lane == "ego_lane" and by["lead"].motion == "same_direction"
    assert by["side"].lane == "left_lane" and by["side"].reasons == ["adjacent_lane"]
    # Cap and a changed threshold.
    assert [o.track_id for o in select_critical_objects(f, CriticalObjectPolicy(max_objects=2))] == ["stopped", "ped"]
    assert "light" not in [o.track_id for o in select_critical_objects(f, CriticalObjectPolicy(control_distance_m=30))]
    # Without requiring a 2-D box the unlocated-view object counts too.
    assert "nobox" in [o.track_id for o in select_critical_objects(f, CriticalObjectPolicy(require_box_2d=False))]
    with pytest.raises(ConfigError, match="max_objects"):
        CriticalObjectPolicy(max_objects=-1).validate()


def test_oncoming_and_stop_sign_reasoning():
    f = frame([obj("onc", "car", 25.0, 3.2, vx=-8.0),
               obj("stop", "stop_sign", 18.0, -6.0, size=(0.1, 0.8, 0.8))], command="STRAIGHT")
    ctxs = critical_contexts(f, CriticalObjectPolicy())
    by = {c.obj.track_id: c for c in ctxs}
    assert by["onc"].motion == "oncoming" and by["onc"].lane == "oncoming"
    elab = render_elaboration(f, ctxs, random.Random(0), None)
    assert "semantic: stop sign (stop sign)" in elab
    assert "stop at the intersection" in elab and "going straight" in elab
    assert "19.0 m ahead on the right" in elab  # hypot(18, 6) = 18.97 m, bearing 18 deg to the right


def test_summary_refs_and_boxes():
    f = frame([obj("lead", "car", 14.0, 0.2, vx=3.0, box2d=(400, 225, 800, 675))])
    ctxs = critical_contexts(f, CriticalObjectPolicy())
    text = render_summary(f, ctxs, random.Random(1), BoxStyle("internvl"))
    assert "<ref>In CAM_FRONT, a car 14 m ahead in the ego lane, " in text
    assert "</ref><box>[[250, 250, 500, 750]]</box>" in text
    assert "5.0 m/s" in text and "going straight" in text
    plain, _ = describe_frame(f)
    assert "<box>" not in plain and "<ref>In CAM_FRONT, a car 14 m ahead" in plain
    summary, elab = split_answer(render_answer(f, ctxs, random.Random(1), BoxStyle("qwen2-vl")))
    assert summary.count("<ref>") == 1 and "Object 1: semantic: car (vehicle); spatial: <box>(250,250),(500,750)</box>" in elab
    assert "motion:" in elab and "reasoning:" in elab


def test_seeded_variation():
    f = frame([obj("lead", "car", 14.0, 0.2, vx=3.0)])
    ctxs = critical_contexts(f, CriticalObjectPolicy())
    a = [render_answer(f, ctxs, random.Random(s)) for s in range(12)]
    assert a == [render_answer(f, ctxs, random.Random(s)) for s in range(12)]  # deterministic per seed
    assert len(set(a)) >= 3  # several phrasings
    assert describe_frame(f, seed=3) == describe_frame(f, seed=3)


def test_empty_scene_and_kinematics():
    f = frame([])
    assert "no critical" in render_summary(f, [], random.Random(0)).lower() or "nothing critical" in \
        render_summary(f, [], random.Random(0)).lower()
    clip = [frame([obj("lead", "car", 20.0 - 2 * k, 0.0, vx=6.0 - 1.0 * k)], index=k, ts=k * 500_000) for k in range(5)]
    k = track_kinematics(clip, "lead")
    assert k["trend"] == "decelerating" and k["range"] == "approaching"
    assert k["accel_mps2"] == pytest.approx(-2.0) and k["speed_mps"] == pytest.approx(2.0)


def _reasons(f, seeds=range(6)):
    ctxs = critical_contexts(f, CriticalObjectPolicy())
    return {s: {c.obj.track_id: reasoning(c, f, random.Random(s)) for c in ctxs} for s in seeds}


def test_reasoning_is_specific():
    f = frame([obj("lead", "car", 20.0, 0.3, vx=2.0),  # in path, 3 m/s slower than ego
               obj("ped", "pedestrian", 12.0, 3.5, size=(0.6, 0.6, 1.8)),  # standing 3.5 m left of the path
               obj("away", "pedestrian", 10.0, -3.0, vy=-1.2, size=(0.6, 0.6, 1.8)),  # right of ego, walking right
               obj("light", "traffic_light", 30.0, -2.0, attrs=["traffic_light.red"], size=(0.5, 0.5, 1.0)),
               obj("parked", "truck", 15.0, 3.6)], speed=5.0)
    for by in _reasons(f).values():
        assert "20 m ahead" in by["lead"] and ("2.0 vs 5.0 m/s" in by["lead"] or "at 3.0 m/s" in by["lead"])
        assert "3.5 m to the left of ego's path" in by["ped"] and "12.6 m" not in by["ped"]
        assert "away" in by["away"] and "towards" not in by["away"]
        assert "30 m ahead" in by["light"] and "red" in by["light"] and "(6.0 s away at the current 5.0 m/s)" in by["light"]
        assert "stopped truck" in by["parked"] or "stands in the left lane" in by["parked"]
        assert "cut in" not in by["parked"]  # a stationary truck does not cut in
    assert len({by["lead"] for by in _reasons(f).values()}) >= 2  # seeded variation


def test_stopped_ego_sentence():
    f = frame([], speed=0.0)
    assert "stopped (0.0 m/s)" in describe_frame(f, seed=0)[0] or "stands still (0.0 m/s)" in describe_frame(f, seed=0)[0]


def _drivelm_frame():
    tag = "<c1,CAM_FRONT,700.0,480.0>"
    o = Object(track_id="c1", category="car", box=None, velocity=(0.0, 0.0), attributes=["vehicle.moving"],
               boxes_2d={"CAM_FRONT": Box2D((600, 420, 800, 540))})
    qa = [QA("planning", f"What actions could the ego vehicle take based on {tag}? Why take this action and what's "
             "the probability?", "The action is to brake gently, the reason being that it slows down. The "
             "probability of this action is high."),
          QA("prediction", f"Would {tag} be in the moving direction of the ego vehicle?", "Yes."),
          QA("prediction", f"What is the future state of {tag}?", f"The future state of {tag} is to turn left."),
          QA("planning", f"What is the probability of colliding with {tag} after the ego vehicle goes straight and "
             "keeps the same speed?", "High."),
          QA("perception", f"What is the moving status of object {tag}?", "Going ahead."),
          QA("prediction", f"Will {tag} be in the moving direction of <c2,CAM_FRONT,1.0,2.0>?", "No.")]
    cams = {"CAM_FRONT": Camera("CAM_FRONT", "CAM_FRONT.jpg", W, H)}
    return Frame("ep", 0, 0, cameras=cams, ego=Ego(), objects=[o], qa=qa,
                 extras={"ego_known": False, "drivelm_objects": {"c1": {"tag": tag, "camera": "CAM_FRONT",
                                                                        "visual_description": "Red SUV."}}})


def test_drivelm_reasoning_quotes_its_qa():
    f = _drivelm_frame()
    assert drivelm_facts(f, "c1") == {"ego_action": "brake gently", "because": "it slows down",
                                      "in_ego_direction": "yes", "future": "turn left", "collision": "high",
                                      "status": "going ahead"}
    ctxs = critical_contexts(f, CriticalObjectPolicy())
    assert [c.reasons for c in ctxs] == [["annotated"]]
    for s in range(4):
        elab = render_elaboration(f, ctxs, random.Random(s), None)
        assert "semantic: red SUV (vehicle)" in elab and "(going ahead)" in elab
        assert "ego should brake gently: it slows down" in elab and "turn left" in elab and "high" in elab
        assert " m ahead" not in elab and "lane" not in elab and "key object for ego" not in elab  # nothing invented


def test_range_trend_is_current():
    # An oncoming car passes ego: distance falls, then grows over the last step -> receding now.
    xs = [20.0, 12.0, 4.0, -0.5, -4.0]
    clip = [frame([obj("onc", "car", x, 3.2, vx=-8.0)], index=k, ts=k * 500_000) for k, x in enumerate(xs)]
    k = track_kinematics(clip, "onc")
    assert k["range"] == "receding" and k["trend"] == "constant" and k["speed_mps"] == pytest.approx(8.0)
    ctxs = critical_contexts(clip[-1], CriticalObjectPolicy())
    assert "has already passed ego" in reasoning(ctxs[0], clip[-1], random.Random(0)) or \
        "is past ego" in reasoning(ctxs[0], clip[-1], random.Random(0))


def test_crosser_leaving_the_path_is_not_across_it():
    policy = CriticalObjectPolicy()
    leaving = Object("p1", "pedestrian", box=Box3D((7.0, -3.0, 0.9), (0.6, 0.6, 1.8)), velocity=(0.0, -1.2))
    entering = Object("p2", "pedestrian", box=Box3D((7.0, -3.0, 0.9), (0.6, 0.6, 1.8)), velocity=(0.0, 1.2))
    on_path = Object("p3", "pedestrian", box=Box3D((7.0, -1.0, 0.9), (0.6, 0.6, 1.8)), velocity=(0.0, -1.2))
    assert lane_of(leaving, motion_of(leaving, policy)[0], policy) == "right_lane"
    assert lane_of(entering, motion_of(entering, policy)[0], policy) == "crossing"
    assert lane_of(on_path, motion_of(on_path, policy)[0], policy) == "crossing"


def test_stationary_object_on_course_is_reached_by_ego():
    ped = Object("p", "pedestrian", box=Box3D((18.0, 0.5, 0.9), (0.6, 0.6, 1.8)), velocity=(0.0, 0.0),
                 attributes=["pedestrian.standing"])
    frame = Frame("e", 0, 0, ego=Ego(speed=8.7, velocity=(8.7, 0.0)), command="LANE_FOLLOW", objects=[ped])
    [ctx] = critical_contexts(frame, CriticalObjectPolicy(require_box_2d=False))
    assert ctx.reasons[0] == "collision_risk" and ctx.motion == "stationary"
    texts = {reasoning(ctx, frame, random.Random(s)) for s in range(6)}
    assert all("may reach" not in t for t in texts)
    assert any("ego would reach the stationary pedestrian" in t for t in texts)
