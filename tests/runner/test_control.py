"""control=pid: the PID controllers track a target-speed step, a stop and a lane change on a real highway-env road
(the ego's own 10 Hz sub-steps), the PID's anti-windup holds, and a short drive with control=pid runs."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.runner.control import PID, Gains, PIDConfig, PIDControl
from workbench.sim import ensure_headless

ensure_headless()

from highway_env.road.road import Road, RoadNetwork  # noqa: E402

from workbench.sim.ego import EgoVehicle  # noqa: E402

SIM_HZ = 10
LANE = ("0", "1", 1)


def _drive(controller, decisions: dict[int, str], v0_mps: float = 20.0, seconds: int = 8) -> np.ndarray:
    """Rows (t s, speed m/s, lateral offset to the target lane's centre m, wheel angle rad) per 0.1 s sub-step
    of an ego alone on a straight 3-lane road, ``decisions`` at 2 Hz (index -> meta-action; none at the other
    steps, so the targets the last one set are tracked)."""
    net = RoadNetwork.straight_road_network(lanes=3, length=10_000)
    road = Road(network=net, np_random=np.random.RandomState(0))
    lane = net.get_lane(LANE)
    ego = EgoVehicle(road, lane.position(50.0, 0.0), lane.heading_at(50.0), v0_mps)
    ego.lane_index = ego.target_lane_index = LANE
    ego.target_speed, ego.dt, ego.controller, ego.mode = v0_mps, 1.0 / SIM_HZ, controller, "meta"
    road.vehicles.append(ego)
    rows = []
    for k in range(seconds * 2):
        if k in decisions:
            ego.decide(decisions[k])
        for _ in range(SIM_HZ // 2):
            ego.act()
            ego.step(1.0 / SIM_HZ)
            y_m = net.get_lane(ego.target_lane_index).local_coordinates(ego.position)[1]
            rows.append((len(rows) / SIM_HZ, ego.speed, y_m, ego.action["steering"]))
    return np.array(rows)


def _first(rows: np.ndarray, mask: np.ndarray) -> float:
    assert mask.any()
    return float(rows[np.argmax(mask), 0])


def test_pid_tracks_a_target_speed_step():
    rows = _drive(PIDControl(), {0: "AC"})  # target 20 -> 25 m/s
    t, v = rows[:, 0], rows[:, 1]
    assert _first(rows, np.abs(v - 25.0) < 0.5) <= 2.5  # within 0.5 m/s of the new target in 2.5 s
    assert v.max() < 25.5  # overshoot under 0.5 m/s
    assert np.abs(v[t >= 5.0] - 25.0).max() < 0.1  # settled: within 0.1 m/s from 5 s on
    # the acceleration bound (+3 m/s²) is respected: 5 m/s take at least 5/3 s
    assert _first(rows, v >= 24.99) >= 5.0 / 3.0 - 0.1


@pytest.mark.parametrize("controller", [PIDControl(), None])
def test_stop_brakes_at_the_bound_to_a_standstill_under_either_controller(controller):
    rows = _drive(controller, {0: "STOP"})  # rows hold the speed after each 0.1 s sub-step
    v = rows[:, 1]
    assert np.allclose(np.diff(np.r_[20.0, v[:33]]), -0.6)  # 6 m/s² from the first sub-step on, no creeping tail
    assert v.min() >= 0.0 and (v[34:] == 0.0).all()  # standing after 20 / 6 = 3.3 s, never reversing


@pytest.mark.parametrize("v0_mps", [8.0, 20.0, 35.0])
def test_pid_changes_lane_and_the_lateral_offset_settles(v0_mps):
    rows = _drive(PIDControl(), {0: "LCR"}, v0_mps=v0_mps)  # one lane (4 m) to the right
    t, y = rows[:, 0], rows[:, 2]
    assert y[0] < -3.5  # the offset is measured to the new lane's centre: it starts a lane away
    assert _first(rows, np.abs(y) < 0.2) <= 2.0  # within 0.2 m of the new centre line in 2 s
    assert np.abs(y[t >= 6.0]).max() < 0.05  # settled, no sustained oscillation
    assert y.max() < 0.2  # overshoot past the centre line under 0.2 m
    assert np.abs(rows[:, 3]).max() < np.pi / 4  # under the 60° lock: a lane change, not a swerve


def test_pid_and_highway_controllers_reach_the_same_targets():
    for dec in ("AC", "LCL"):
        a, b = _drive(PIDControl(), {0: dec}), _drive(None, {0: dec})
        assert abs(a[-1, 1] - b[-1, 1]) < 0.1 and abs(a[-1, 2] - b[-1, 2]) < 0.05


def test_pid_anti_windup_and_limits():
    pid = PID(Gains(kp=1.0, ki=1.0, kd=0.0, integral_limit=0.5), lo=-1.0, hi=1.0)
    for _ in range(100):  # a large error held: the output saturates, the integral does not wind up
        assert pid.step(10.0, 0.1) == 1.0
    assert pid.integral <= 0.5
    # error reverses: the output leaves saturation at once (a wound-up integral would hold it at +1)
    assert pid.step(-0.5, 0.1) < 0.0
    clamp = PID(Gains(kp=0.0, ki=1.0, kd=0.0, integral_limit=0.3), lo=-5.0, hi=5.0)
    for _ in range(50):
        u = clamp.step(1.0, 0.1)
    assert u == pytest.approx(0.3)  # the integral term's share is clamped at integral_limit
    d = PID(Gains(kp=0.0, ki=0.0, kd=2.0, integral_limit=0.0), lo=-20.0, hi=20.0)
    assert d.step(1.0, 0.1) == 0.0 and d.step(1.5, 0.1) == pytest.approx(10.0)  # kd * (1.5 - 1.0) / 0.1


def test_pid_config_defaults_are_the_papers_gains_and_bad_values_are_refused():
    from workbench.config import from_dict
    from workbench.errors import ConfigError
    from workbench.runner.config import DriveConfig

    c = PIDConfig()
    assert (c.lon_kp, c.lon_ki, c.lon_kd, c.lat_kp, c.lat_ki, c.lat_kd) == (1.95, 0.05, 0.2, 1.0, 0.05, 0.0)
    cfg = from_dict(DriveConfig, {"bundle": "b", "out": "o", "control": "pid", "pid": {"lon_kp": 1.0}})
    assert cfg.control == "pid" and cfg.pid.lon_kp == 1.0 and cfg.pid.lat_kp == 1.0
    assert from_dict(DriveConfig, {"bundle": "b", "out": "o"}).control == "highway"  # the default
    with pytest.raises(ConfigError, match="control"):
        from_dict(DriveConfig, {"bundle": "b", "out": "o", "control": "mpc"})
    with pytest.raises(ConfigError, match="lat_kd"):
        from_dict(DriveConfig, {"bundle": "b", "out": "o", "pid": {"lat_kd": -1.0}})


def test_closed_loop_env_with_pid_drives_traffic():
    """The controller rides along ClosedLoopEnv (reset per episode); teacher decisions in real traffic."""
    from workbench.agent.rules import decide_frame
    from workbench.sim.env import ClosedLoopEnv
    from workbench.sim.highway import SimConfig

    ctrl = PIDControl()
    with ClosedLoopEnv(config=SimConfig(scenario="highway", steps=12), controller=ctrl) as env:
        for seed in (3, 4):
            obs = env.reset(seed)
            assert env.sim.ego.controller is ctrl and ctrl.speed.prev_error is None
            for _ in range(12):
                obs, ev = env.step(decide_frame(obs.frame).action)
                if ev.done:
                    break
            assert ev.step >= 1 and ctrl.speed.prev_error is not None
            assert 0.0 <= obs.ego.speed <= 40.0
