"""Episode parameters (the diversity knobs) and the merge scenario's extra traffic."""

from __future__ import annotations

import numpy as np

from workbench.sim.highway import EpisodeParams, HighwaySim, SimConfig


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
