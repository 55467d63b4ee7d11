"""The BEV's geometry covers what D names, and ``visible`` / ``drawn_fraction`` read a logged frame as the
renderer drew it."""

from __future__ import annotations

import pytest

from workbench.agent.facts import FactsConfig, facts_from_frame
from workbench.logs.schema import Box3D, Ego, Frame, Object
from workbench.sim.view import BevView, d_extent_m, drawn_fraction, ego_view_geometry, visible


def _frame(*objects: Object, heading: float = 0.0, extras: dict | None = None) -> Frame:
    return Frame(episode_id="e", index=0, timestamp_us=0, token="e/0", ego=Ego(position=(10.0, -4.0, 0.0),
                 heading=heading), objects=list(objects), extras=extras or {})


def _car(forward_m: float, left_m: float, yaw: float = 0.0, tid: str = "v1") -> Object:
    return Object(track_id=tid, category="car", box=Box3D(center=(forward_m, left_m, 0.75), size=(5.0, 2.0, 1.5),
                                                          yaw=yaw))


def test_the_ego_view_covers_the_ranges_d_names():
    assert d_extent_m("highway") == {"ahead": 68.0, "behind": 38.0, "left": 16.0, "right": 16.0}
    assert d_extent_m("roundabout")["left"] == d_extent_m("intersection")["right"] == 63.0
    w, h, c = ego_view_geometry("merge")
    assert (w, h) == (160, 530) and c == pytest.approx((0.5, 68 / 106))
    assert ego_view_geometry("intersection")[:2] == (630, 530)
    assert ego_view_geometry("highway", 2.0)[:2] == (64, 212)
    # D's ranges drive the extent: a longer range ahead is a taller image
    assert d_extent_m("highway", FactsConfig(range_ahead_m=80.0))["ahead"] == 88.0
    v = BevView.for_scenario("ego", "roundabout")
    assert (v.width, v.height, v.scale) == (630, 530, 5.0) and v.centering == pytest.approx((0.5, 68 / 106))
    ext = v.describe()["extent_m"]
    assert ext == {"ahead": 68.0, "behind": 38.0, "left": 63.0, "right": 63.0}
    assert BevView.from_description(v.describe()).__dict__ == v.__dict__
    world = BevView.for_scenario("world", "highway")
    assert (world.width, world.height, world.scale, world.centering) == (640, 360, 5.5, (0.3, 0.5))
    assert BevView.for_scenario("ego", "highway", width=100, centering=(0.5, 0.5)).width == 100


def test_visible_on_hand_made_frames():
    lane = BevView.for_scenario("ego", "highway")
    junction = BevView.for_scenario("ego", "intersection")
    lead = _car(62.4 + 2.5, 0.0)  # a lead 60 m ahead bumper to bumper, D's farthest
    assert drawn_fraction(_frame(lead), lead, lane) == 1.0
    assert visible(_frame(lead), lead, lane)
    behind = _car(-(30 + 2.4 + 2.5), 4.0)  # 30 m behind in the left lane
    assert drawn_fraction(_frame(behind), behind, lane) == 1.0
    crossing = _car(20.0, -40.0, yaw=1.5708)  # crossing, 40 m to the right
    assert drawn_fraction(_frame(crossing), crossing, lane) == 0.0 and not visible(_frame(crossing), crossing, lane)
    assert visible(_frame(crossing), crossing, junction)
    edge = _car(68.0, 0.0)  # centre on the top edge: half of it drawn
    assert drawn_fraction(_frame(edge), edge, lane) == pytest.approx(0.5)
    assert visible(_frame(edge), edge, lane) and not visible(_frame(edge), edge, lane, min_fraction=0.6)
    far = _car(75.0, 0.0)
    assert drawn_fraction(_frame(far), far, lane.describe()) == 0.0  # the episode.json entry works the same
    assert drawn_fraction(_frame(), Object(track_id="x", category="car"), lane) == 0.0  # no 3-D box
    # the world view: north-up around bev_origin; the ego at world (10, -4) = highway-env (10, 4), facing +x
    world = BevView("world", 100, 50, 2.0, (0.5, 0.5))
    ahead = _car(10.0, 0.0)  # highway-env (20, 4): pixel (20 * 2, 4 * 2) with the origin at (0, 0)
    f = _frame(ahead, extras={"bev_origin": [0.0, 0.0]})
    assert drawn_fraction(f, ahead, world) == 1.0
    f_far = _frame(ahead, extras={"bev_origin": [30.0, 0.0]})  # the view starts 10 m past the car's centre
    assert drawn_fraction(f_far, ahead, world) == 0.0
    turned = _frame(ahead, heading=3.14159, extras={"bev_origin": [0.0, 0.0]})  # facing -x: the car at x = 0
    assert drawn_fraction(turned, ahead, world) == pytest.approx(0.5, abs=0.01)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A roundabout and a merge episode with the simulator's default view, the D-covering one (2 px/m keeps it
    quick)."""
    pytest.importorskip("highway_env")
    from workbench.sim.highway import SimConfig
    from workbench.sim.recorder import CollectConfig, collect

    out = {}
    for scenario in ("roundabout", "merge"):
        sim = SimConfig(steps=8, pixels_per_metre=2.0)
        out[scenario] = tmp_path_factory.mktemp(scenario) / "c"
        collect(CollectConfig(scenarios=[scenario], episodes=1, seed=5, policy="teacher", sim=sim), out[scenario],
                progress=False)
    return out


def test_drawn_fraction_is_the_logged_visibility_and_d_objects_are_drawn(collected):
    from workbench.logs.native import NativeReader, finished_episode_dirs, read_episode_dir

    compared = named = drawn = 0
    for root in collected.values():
        for ep_dir in finished_episode_dirs(root):
            ep = read_episode_dir(ep_dir, None)
            camera = ep.extras["cameras"]["BEV"]
            w, h, c = ego_view_geometry(ep.extras["scenario"], 2.0)  # the default view of its scenario
            assert (camera["width"], camera["height"]) == (w, h) and camera["ego_centering"] == pytest.approx(c)
            for fr in ep.frames:
                by_id = {o.track_id: o for o in fr.objects}
                for o in fr.objects:
                    logged = o.boxes_2d["BEV"].visibility if "BEV" in o.boxes_2d else 0.0
                    assert drawn_fraction(fr, o, camera) == pytest.approx(logged, abs=0.01), (ep_dir.name, fr.index)
                    compared += 1
                for _, of in facts_from_frame(fr).named():
                    named += 1
                    drawn += visible(fr, by_id[of.track_id], camera)
        assert len(list(NativeReader(root).iter_episodes())) == 1
    assert compared >= 30 and named >= 10
    assert drawn == named  # every object D names is in the picture
