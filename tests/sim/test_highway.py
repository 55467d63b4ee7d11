"""Episode parameters (the diversity knobs), the merge scenario's extra traffic, and what frames log about the
road: neighbour lanes, their kinds and the conflicts predicted along the lanes' paths."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.sim.highway import EpisodeParams, HighwaySim, SimConfig
from workbench.testing.sim_scenes import observed, placed_scene


def test_episode_params_are_reproducible_and_diverse():
    cfg = SimConfig(scenario="highway", steps=40)
    draws = [EpisodeParams.draw(cfg, s) for s in range(200)]
    assert draws[:20] == [EpisodeParams.draw(cfg, s) for s in range(20)]  # same seed, same episode
    hard = np.mean([p.hard_brake_step is not None for p in draws])
    assert 0.4 < hard < 0.6  # hard_brake_prob = 0.5
    assert all(1 <= len(p.speed_changes) <= 3 for p in draws)
    assert all(20.0 <= p.ego_target_speed <= 32.0 and 0.0 <= p.lane_change_gain <= 0.1 for p in draws)
    assert np.mean([p.ego_target_speed > 25.0 for p in draws]) > 0.5  # mostly faster than the traffic
    assert len({p.vehicles for p in draws}) > 10 and len({p.lanes for p in draws}) == 2
    none = [EpisodeParams.draw(SimConfig(scenario="highway", hard_brake_prob=0.0), s) for s in range(20)]
    assert all(p.hard_brake_step is None for p in none)
    junction = EpisodeParams.draw(SimConfig(scenario="roundabout"), 0)
    assert junction.hard_brake_step is None and junction.lane_change_gain is None and junction.destination
    assert junction.speed_changes and all(5.0 <= v <= 12.0 for _, v in junction.speed_changes)


def test_the_default_camera_is_the_scenarios_view_and_explicit_settings_win():
    """Left None, the image size is the scenario's D-covering view; an explicit width / height still wins."""
    lane, junction = SimConfig(scenario="highway"), SimConfig(scenario="intersection")
    assert (lane.image_width, lane.image_height, lane.pixels_per_metre) == (None, None, 5.0)
    views = {}
    for cfg in (lane, junction, SimConfig(scenario="merge", image_width=96, image_height=64),
                SimConfig(scenario="roundabout", view="world")):
        sim = HighwaySim(cfg)
        try:
            sim.reset(1)
            img = sim.observe().image
            views[cfg.scenario] = (sim.view.width, sim.view.height, img.shape[:2], sim.centering)
            assert sim.episode_extras()["cameras"]["BEV"]["width"] == sim.view.width
        finally:
            sim.close()
    ego_at = pytest.approx((0.5, 68 / 106))  # 68 m ahead, 38 m behind the ego's centre
    assert views["highway"] == (160, 530, (530, 160), ego_at)
    assert views["intersection"] == (630, 530, (530, 630), ego_at)
    assert views["merge"] == (96, 64, (64, 96), ego_at)
    assert views["roundabout"] == (640, 360, (360, 640), (0.5, 0.5))


def test_merge_gets_the_drawn_number_of_vehicles_without_overlaps():
    sim = HighwaySim(SimConfig(scenario="merge", vehicles=9, image_width=64, image_height=48))
    try:
        sim.reset(3)
        vehicles = sim.env.road.vehicles
        assert len(vehicles) == 10  # the ego and 9 others (stock 4 + 5 extra)
        gaps = [np.linalg.norm(v.position - w.position) for v in vehicles for w in vehicles if v is not w]
        assert min(gaps) > 4.5  # no car spawned onto another (stock cars are >= ~5 m apart)
        assert not any(v.crashed for v in vehicles)
        first = [tuple(v.position) for v in vehicles]
        sim.reset(3)
        assert [tuple(v.position) for v in sim.env.road.vehicles] == first
        assert sim.ego.LANE_CHANGE_MIN_ACC_GAIN == sim.params.lane_change_gain
    finally:
        sim.close()


def test_speed_limit_is_logged_and_follows_speed_changes():
    from workbench.sim.highway import HighwaySim, SimConfig

    sim = HighwaySim(SimConfig(scenario="highway", steps=12, image_width=160, image_height=90, vehicles=4))
    sim.reset(7)
    changes = dict(sim.params.speed_changes)
    limits = []
    for _ in range(12):
        snap = sim.observe()
        limits.append(snap.extras["speed_limit_mps"])
        sim.advance("EXPERT")
    assert limits[0] == round(sim.params.ego_target_speed, 4)
    for step, speed in changes.items():
        if step + 1 < len(limits):
            assert limits[step + 1] == round(speed, 4)


def test_adjacent_lanes_follow_the_lane_index_and_skip_the_merge_lane():
    """Frames log which neighbour lanes a lane change may enter (agent.facts reads it): by the ego's lane id
    among lane_count lanes, never the merge's ending acceleration lane."""
    from workbench.agent.facts import lane_exists

    sim = HighwaySim(SimConfig(scenario="merge", vehicles=2, image_width=64, image_height=48))
    try:
        sim.reset(3)
        seen = set()
        for _ in range(30):
            ex = sim.observe().extras
            lane_id, count, adj = ex["lane_id"], ex["lane_count"], ex["adjacent_lanes"]
            assert adj["left"] == (lane_id > 0)
            _from, _to, _ = sim.ego.lane_index
            lanes = sim.env.road.network.graph[_from][_to]
            right_ok = lane_id + 1 < count and not getattr(lanes[lane_id + 1], "forbidden", False)
            assert adj["right"] == right_ok
            assert lane_exists("left", ex) == adj["left"] and lane_exists("right", ex) == adj["right"]
            seen.add((tuple(sim.ego.lane_index[:2]), lane_id, count, adj["right"]))
            sim.advance("EXPERT")
        # On the merge road section the main road's right lane next to the acceleration lane is not enterable.
        assert any(count == 3 and lane_id == 1 and not right for _, lane_id, count, right in seen), seen
    finally:
        sim.close()


# -- what the frame says about paths and lanes (sim.highway_paths, read by agent.facts) -------------------------

def _d(facts) -> str:
    import random

    from workbench.agent.facts_text import describe_facts

    return describe_facts(facts, random.Random(0))


def test_a_crossing_car_level_with_the_ego_is_in_d_with_its_time_to_conflict():
    # The ego stands in the intersection (straight on, 7 m into the junction); a car on the crossing road comes
    # from the left, level with it (its length overlaps the ego's), 15 m to the side, at 8 m/s.
    sim, [car] = placed_scene("intersection", ("ir0", "il2", 0), 7.0, 0.0, "o2", [(("o1", "ir1", 0), 98.0, 8.0, "o3")])
    try:
        frame, f = observed(sim)
        [obj] = frame.objects
        assert abs(obj.box.center[0]) < 2.4 + obj.box.size[0] / 2 and obj.box.center[1] == pytest.approx(15.0, abs=0.5)
        conflict = frame.extras["path_conflicts"][obj.track_id]
        assert conflict["t_s"] == pytest.approx(1.4, abs=0.15)  # 15 m at 8 m/s, less the two half widths
        [x] = f.crossing
        assert x.position == "beside" and x.conflict_ttc_s == round(conflict["t_s"], 1)
        assert f.nearest_conflict() is x
        assert (f"Crossing traffic: a car beside ego crossing ego's path from the left at 8.0 m/s, 15 m to the left, "
                f"passing close to ego in {x.conflict_ttc_s:.1f} s.") in _d(f)
    finally:
        sim.close()


def test_a_roundabout_car_on_its_curved_path_towards_the_ego_is_on_a_collision_course():
    # The ego enters the ring; a car on the ring's inner lane, 12 m ahead and 19 m to the left, drives along the
    # curve towards the entry. Its straight-line extrapolation (the tangent) misses the ego, the ring does not.
    sim, [car] = placed_scene("roundabout", ("ses", "se", 0), 10.0, 6.0, "nxs", [(("we", "sx", 0), 10.0, 8.0, "exs")])
    try:
        _, straight = observed(sim, drop=("path_conflicts",))
        assert [o.conflict_ttc_s for o in straight.crossing] == [None]
        assert "not on a collision course" in _d(straight)
        frame, f = observed(sim)
        [x] = f.crossing
        assert x.conflict_ttc_s is not None and 3.0 <= x.conflict_ttc_s <= 5.0
        assert f"passing close to ego in {x.conflict_ttc_s:.1f} s" in _d(f)
        for _ in range(10):  # and it does hit the ego that drives on
            sim.advance("IDLE")
            if sim.ego.crashed:
                break
        assert sim.ego.crashed and car.crashed
    finally:
        sim.close()


def test_the_merge_acceleration_lane_is_named_with_what_is_in_it():
    # The ego on the main road's right lane beside the acceleration lane (80 m long), 20 m along it; a car in the
    # acceleration lane 10 m ahead. Not a lane to change into, but a lane, with its car and its end.
    sim, _ = placed_scene("merge", ("b", "c", 1), 20.0, 25.0, "d", [(("b", "c", 2), 30.0, 22.0, None)])
    try:
        frame, f = observed(sim)
        assert frame.extras["lane_kinds"]["right"] == {"kind": "acceleration", "ends_m": 60.0}
        assert frame.extras["adjacent_lanes"]["right"] is False
        assert f.right.kind == "acceleration" and f.right.exists is True and not f.right.free
        assert f.right.ahead is not None and f.right.ahead.gap_m == 5.0
        d = _d(f)
        assert "Right lane: a car 5 m ahead in the right lane at 22.0 m/s" in d
        assert "not free for a lane change (it is the acceleration lane, which ends in 60 m)." in d
        assert "rightmost" not in d
    finally:
        sim.close()


def test_on_the_on_ramp_d_names_the_main_road_traffic_it_merges_into():
    # The ego on the on-ramp (14.5 m right of the main road's left lane), 90 m along it at 17.9 m/s; a car on
    # the main road's left lane 14.7 m ahead at 17.6 m/s. No neighbour lane, but the road the ramp joins.
    sim, _ = placed_scene("merge", ("j", "k", 0), 90.0, 17.9, "d", [(("a", "b", 0), 104.7, 17.6, None)])
    try:
        frame, f = observed(sim)
        assert frame.extras["merge_side"] == "left" and frame.extras["adjacent_lanes"]["left"] is False
        [car] = f.merging
        assert (car.lane, car.gap_m, car.y_m, car.speed_mps) == ("main_road", 10.0, 14.5, 17.6)
        assert ("Merging traffic (ego's lane joins the main road on the left): a car 10 m ahead on the main road at "
                "17.6 m/s, 14 m to the left, closing at 0.3 m/s.") in _d(f)
    finally:
        sim.close()
    sim, _ = placed_scene("merge", ("b", "c", 1), 20.0, 25.0, "d", [])  # on the main road the ego merges nowhere
    try:
        frame, f = observed(sim)
        assert frame.extras["merge_side"] is None and f.merge_side is None and "Merging" not in _d(f)
    finally:
        sim.close()


def test_the_oncoming_lane_at_an_intersection_is_named_oncoming():
    # On the approach to the junction the lane to the ego's left is the exit lane of the same road: oncoming.
    sim, _ = placed_scene("intersection", ("o0", "ir0", 0), 60.0, 8.0, "o2", [(("il0", "o0", 0), 35.0, 8.0, None)])
    try:
        frame, f = observed(sim)
        assert frame.extras["lane_kinds"]["left"]["kind"] == "oncoming"
        assert frame.extras["lane_kinds"]["right"]["kind"] == "none"
        assert f.left.kind == "oncoming" and not f.left.free and f.right.exists is False
        d = _d(f)
        assert "Left lane: none" not in d
        assert "Left lane: a car " in d and " oncoming at 8.0 m/s" in d
        assert "not free for a lane change (it is the oncoming lane)." in d
        assert "Oncoming traffic: a car " in d
    finally:
        sim.close()


def test_paths_follow_the_lanes_curves():
    from workbench.sim.highway_paths import lane_path

    sim, [car] = placed_scene("roundabout", ("ser", "ses", 0), 20.0, 8.0, "nxs", [(("se", "ex", 1), 2.0, 8.0, "nxs")])
    try:
        pts, heads = lane_path(car, sim.env.road.network, 30.0)
        radius = np.hypot(pts[:, 0], pts[:, 1])
        assert np.all(np.abs(radius - 24.0) < 0.05)  # the ring's outer lane, radius 24 m, centre (0, 0)
        assert abs(heads[-1] - heads[0]) == pytest.approx(30.0 / 24.0, abs=0.02)  # the angle the arc turns
        assert len(pts) == 61
    finally:
        sim.close()
