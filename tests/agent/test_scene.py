"""The critical-object policy and the scene description D as the runner renders it (no builder code)."""

from __future__ import annotations

import random

import pytest

from workbench.agent.scene import REASON_PRIORITY, CriticalObjectPolicy, assess_object, critical_contexts
from workbench.agent.scene_text import describe_frame, render_summary
from workbench.logs.schema import Box2D, Box3D, Camera, Ego, Frame, Object


def _frame(objects, speed=10.0, command="LANE_FOLLOW"):
    return Frame("ep", 3, 0, ego=Ego(speed=speed, velocity=(speed, 0.0)), command=command, objects=objects,
                 cameras={"CAM_FRONT": Camera("CAM_FRONT", "f.jpg", 1600, 900)})


def _obj(tid, cat, x, y, vx=0.0, vy=0.0, attrs=()):
    return Object(tid, cat, box=Box3D((x, y, 0.8), (4.5, 1.9, 1.6)), velocity=(vx, vy), attributes=list(attrs),
                  boxes_2d={"CAM_FRONT": Box2D((700, 400, 900, 560), 0.9)})


def test_rules_priority_and_order():
    f = _frame([_obj("far", "car", 45.0, 0.2, vx=10.0), _obj("light", "traffic_light", 30.0, 5.0,
                                                                  attrs=["traffic_light.red"]),
                _obj("ped", "pedestrian", 12.0, -4.0), _obj("side", "car", 5.0, 3.5, vx=10.0),
                _obj("gone", "car", 90.0, 20.0)])
    ctxs = critical_contexts(f, CriticalObjectPolicy())
    assert [c.obj.track_id for c in ctxs] == ["light", "ped", "far", "side"]
    assert [c.reasons[0] for c in ctxs] == ["traffic_control", "vru_near_path", "in_path", "adjacent_lane"]
    assert ctxs[0].light_state == "red" and ctxs[1].side == "ahead on the right"
    assert ctxs[0].score == REASON_PRIORITY["traffic_control"] + 1 / (1 + ctxs[0].distance_m)
    assert critical_contexts(f, CriticalObjectPolicy(max_objects=2)) == ctxs[:2]


def test_collision_risk_and_box_requirement():
    stopped = _obj("s", "car", 20.0, 0.0)  # ego at 10 m/s: closest approach (centres) in 2 s
    [ctx] = critical_contexts(_frame([stopped]), CriticalObjectPolicy())
    assert ctx.reasons == ["collision_risk", "in_path"] and ctx.ttc_s == pytest.approx(2.0) and ctx.motion == "stationary"
    boxless = Object("b", "car", box=Box3D((20.0, 0.0, 0.8), (4.5, 1.9, 1.6)))
    assert assess_object(boxless, _frame([boxless]), CriticalObjectPolicy()) is None
    assert assess_object(boxless, _frame([boxless]), CriticalObjectPolicy(require_box_2d=False)).camera is None


def test_summary_has_refs_without_boxes_and_is_deterministic():
    f = _frame([_obj("lead", "car", 15.0, 0.0, vx=8.0)])
    text, ctxs = describe_frame(f, CriticalObjectPolicy(), seed=7)
    assert text == describe_frame(f, CriticalObjectPolicy(), seed=7)[0]
    assert "<ref>In CAM_FRONT, a car 15 m ahead in the ego lane, " in text and "<box>" not in text
    assert text.startswith(("Ego is following the lane at 10.0 m/s.", "The ego vehicle is following the lane",
                            "Ego drives at 10.0 m/s"))
    empty = render_summary(_frame([]), [], random.Random(0))
    assert "critical" in empty.lower() or "clear" in empty.lower()


def test_collision_risk_follows_the_sources_path_prediction():
    # Straight-line: the crosser 20 m ahead and 10 m to the left reaches the ego's path as the ego does (2 s).
    crosser = _obj("x", "car", 20.0, 10.0, vy=-5.0)
    f = _frame([crosser])
    [ctx] = critical_contexts(f, CriticalObjectPolicy())
    assert ctx.reasons[0] == "collision_risk" and ctx.ttc_s == pytest.approx(2.0, abs=0.1)
    # The simulator's paths say its route turns away (no conflict): 10 m to the side, nothing makes it critical.
    f.extras["path_conflicts"] = {"x": {"t_s": None, "gap_m": 6.0}}
    assert critical_contexts(f, CriticalObjectPolicy()) == []
    # ... or that they meet in 1.2 s, where the straight line says they never would.
    f.extras["path_conflicts"] = {"x": {"t_s": 1.2, "gap_m": -1.0}}
    apart = _obj("x", "car", 20.0, 10.0, vy=5.0)
    f.objects = [apart]
    [ctx] = critical_contexts(f, CriticalObjectPolicy())
    assert ctx.reasons[0] == "collision_risk" and ctx.ttc_s == 1.2
