"""DiLu's highway-env protocol as scenario presets: fixed traffic, no scripted events, 30 decisions."""

import dataclasses

import pytest

from workbench.errors import ConfigError
from workbench.sim.highway_config import EpisodeParams, SimConfig
from workbench.sim.presets import SCENARIO_NAMES, preset_record, sim_config


@pytest.mark.parametrize("name,lanes,density", [("dilu", 4, 2.0), ("dilu-l5d2.5", 5, 2.5), ("dilu-l5d3", 5, 3.0)])
def test_dilu_presets_fix_the_traffic(name, lanes, density):
    cfg = sim_config(name, steps=40)  # the protocol's 30 decisions win over the caller's steps
    assert (cfg.scenario, cfg.lanes, cfg.density, cfg.vehicles, cfg.steps) == ("highway", lanes, density, 15, 30)
    for seed in range(5):
        p = EpisodeParams.draw(cfg, seed)
        plain = EpisodeParams.draw(SimConfig(scenario="highway", steps=30), seed)
        assert (p.lanes, p.density, p.vehicles) == (lanes, density, 15)
        assert p.hard_brake_step is None and p.speed_changes == []
        assert p.ego_target_speed == plain.ego_target_speed  # the other draws of a seed are unchanged
    rec = preset_record(name, cfg)
    assert rec["preset"] == name and rec["sim"]["lanes"] == lanes and rec["sim"]["steps"] == 30


def test_plain_scenarios_take_overrides_and_unknown_names_fail():
    assert sim_config("merge", steps=12).steps == 12 and preset_record("merge", sim_config("merge"))["preset"] is None
    assert set(SCENARIO_NAMES) >= {"highway", "merge", "roundabout", "intersection", "dilu"}
    with pytest.raises(ConfigError, match="not one of"):
        sim_config("dilu-l9")


def test_dilu_episode_has_the_stated_road():
    from workbench.sim.highway import HighwaySim

    cfg = dataclasses.replace(sim_config("dilu"), image_width=64, image_height=48)
    sim = HighwaySim(cfg)
    try:
        sim.reset(3)
        env = sim.env.unwrapped
        assert env.config["lanes_count"] == 4 and env.config["vehicles_density"] == 2.0
        assert len(env.road.vehicles) == 16  # 15 others + the ego
        assert len(env.road.network.all_side_lanes(env.vehicle.lane_index)) == 4
    finally:
        sim.close()


def test_a_preset_collection_records_the_preset_road(tmp_path):
    from workbench.config import load_config
    from workbench.logs.native import finished_episode_dirs, read_episode_dir
    from workbench.sim.recorder import CONFIG_FILE, CollectConfig, collect

    cfg = load_config(CollectConfig, None, ["scenarios=[dilu, merge]", "episodes=2", "sim.steps=3",
                                            "sim.image_width=64", "sim.image_height=48"])
    collect(cfg, tmp_path / "sim", progress=False)
    eps = {e.map_name: e for e in (read_episode_dir(d) for d in finished_episode_dirs(tmp_path / "sim"))}
    assert set(eps) == {"dilu", "merge"}
    dilu = eps["dilu"]  # the preset's 30 decisions, not sim.steps (unless it crashed before)
    assert len(eps["merge"].frames) == 3 and (len(dilu.frames) == 30 or dilu.extras["end"] == "crashed")
    assert len(dilu.frames) > 3
    assert eps["dilu"].extras["scenario"] == "highway"
    assert eps["dilu"].extras["params"]["lanes"] == 4 and eps["dilu"].extras["params"]["vehicles"] == 15
    again = load_config(CollectConfig, tmp_path / "sim" / CONFIG_FILE)  # the saved config reloads the preset
    assert again.scenarios == ["dilu", "merge"] and again.sim_config("dilu") == cfg.sim_config("dilu")
    with pytest.raises(ConfigError, match="dilu-l9"):
        load_config(CollectConfig, None, ["scenarios=[dilu-l9]"]).validate()
