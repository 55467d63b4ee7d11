"""Conflicts along the lanes' paths (sim.highway_paths) for the vehicles beside the ego: one that leaves its lane
across the ego's path comes close, one that keeps to its lane does not, and a follower moving in behind the ego is
not the ego's to yield to."""

from __future__ import annotations

import random

import pytest

from workbench.testing.sim_scenes import observed, placed_scene


def test_a_ring_car_leaving_across_the_ego_lane_comes_close():
    # The ego creeps along the ring's outer lane; a car in the inner lane beside it, faster, takes the next exit
    # across the outer lane. Its relation is the left lane, and its path crosses the ego's.
    sim, [car] = placed_scene("roundabout", ("se", "ex", 1), 10.0, 2.0, "nxs", [(("se", "ex", 0), 4.0, 9.0, "exs")])
    try:
        frame, f = observed(sim)
        [obj] = frame.objects
        assert obj.lane_relation == "left_lane"
        t = frame.extras["path_conflicts"][obj.track_id]["t_s"]
        assert t is not None and 1.0 <= t <= 2.0
        assert f.left.beside is not None and f.left.beside.conflict_ttc_s == round(t, 1)
        assert f.nearest_conflict() is f.left.beside
    finally:
        sim.close()


def test_lane_keeping_neighbours_do_not_come_close_and_a_cut_in_does():
    # Highway, ego in the middle lane at 25 m/s: a car it passes in the left lane keeps to it; a car 25 m ahead in
    # the right lane moves into the ego's lane; a faster one behind in the right lane moves in behind the ego.
    sim, [passed, cut_in, follower] = placed_scene("highway", ("0", "1", 1), 100.0, 25.0, None, [
        (("0", "1", 0), 115.0, 20.0, None), (("0", "1", 2), 130.0, 20.0, None), (("0", "1", 2), 85.0, 30.0, None)])
    try:
        cut_in.target_lane_index = follower.target_lane_index = ("0", "1", 1)
        frame, f = observed(sim)
        ids = {sim.track_id(v): v for v in (passed, cut_in, follower)}
        got = {v: frame.extras["path_conflicts"][tid]["t_s"] for tid, v in ids.items()}
        assert got[passed] is None and got[follower] is None
        assert got[cut_in] == pytest.approx(4.6, abs=0.3)
        assert f.right.ahead.conflict_ttc_s == round(got[cut_in], 1) and f.right.behind.conflict_ttc_s is None
        from workbench.agent.facts_text import describe_facts

        assert f"passing close to ego in {f.right.ahead.conflict_ttc_s:.1f} s" in describe_facts(f, random.Random(0))
    finally:
        sim.close()


def test_a_car_entering_the_ring_onto_the_ego_lane_comes_close_with_room_for_its_line():
    # The ego at 9.2 m/s in the ring's outer lane, 3 m into the segment before an entry; a car at 17.9 m/s enters
    # there onto the outer lane just ahead of it. Held at its speed the ego would pass 2.1 m from it (more than the
    # 1.5 m a crossing needs), but the entering car's line through the turn is uncertain by a metre and the ego
    # may speed up: it is a conflict.
    from workbench.sim import highway_paths

    sim, [car] = placed_scene("roundabout", ("ex", "ee", 1), 3.0, 9.2, "nxs", [(("ees", "ee", 0), 1.16, 17.9, "nxs")])
    try:
        frame, f = observed(sim)
        [obj] = frame.objects
        given = frame.extras["path_conflicts"][obj.track_id]
        assert obj.lane_relation == "crossing" and given["t_s"] == pytest.approx(0.8, abs=0.15)
        assert highway_paths.MARGIN_M < given["gap_m"] <= highway_paths.MERGE_MARGIN_M
        assert f.crossing[0].conflict_ttc_s == round(given["t_s"], 1)
    finally:
        sim.close()


def test_a_wreck_across_the_junction_path_blocks_the_route_and_one_beside_it_does_not():
    # intersection-7121-00039: the ego stands before the junction, routed straight on (o0 → o2); a crashed car
    # stands on its path through the junction, 12 m ahead. Moved 6 m to the side, the path is clear of it.
    from workbench.sim.highway_paths import route_blocked

    sim, [wreck] = placed_scene("intersection", ("o0", "ir0", 0), 80.0, 0.0, "o2", [(("o0", "ir0", 0), 92.0, 0.0, None)])
    try:
        wreck.crashed = True
        net = sim.env.road.network
        assert route_blocked(sim.ego, [wreck], net, 30.0)
        assert not route_blocked(sim.ego, [wreck], net, 3.0)  # beyond the 3 m looked at
        wreck.position = wreck.position + 6.0 * __import__("numpy").array([-wreck.direction[1], wreck.direction[0]])
        assert not route_blocked(sim.ego, [wreck], net, 30.0)
        assert not route_blocked(sim.ego, [], net, 30.0)
    finally:
        sim.close()


def test_a_wreck_in_the_lane_is_not_a_blocked_route_where_a_lane_beside_goes_round_it():
    from workbench.sim.highway_paths import route_blocked

    sim, [wreck] = placed_scene("highway", ("0", "1", 1), 100.0, 0.0, None, [(("0", "1", 1), 115.0, 0.0, None)])
    try:
        wreck.crashed = True
        assert not route_blocked(sim.ego, [wreck], sim.env.road.network, 30.0)  # lanes 0 and 2 go round it
    finally:
        sim.close()
