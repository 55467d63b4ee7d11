"""The ego's meta-actions mean what the labels say they did: IDLE holds the speed, DC decelerates, STOP stops
within the label's 2 s from up to 12 m/s, AC accelerates, and a repeated LCL / LCR continues the lane change
under way (one lane, not two), under highway-env's controller and under ``control=pid``."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.runner.control import PIDControl
from workbench.sim import ensure_headless, labels

ensure_headless()

from highway_env.road.road import Road, RoadNetwork  # noqa: E402

from workbench.sim.ego import EgoVehicle  # noqa: E402

SIM_HZ, SUBSTEPS = 10, 5  # 0.5 s decision intervals, as the simulator's
LANE = ("0", "1", 1)
CONTROLLERS = {"highway": lambda: None, "pid": PIDControl}


def _ego(v0_mps: float, target_mps: float, controller=None) -> EgoVehicle:
    """An ego alone in the middle lane of a straight 3-lane road, at ``v0_mps``, its target speed ``target_mps``
    (left over from earlier decisions)."""
    net = RoadNetwork.straight_road_network(lanes=3, length=10_000)
    road = Road(network=net, np_random=np.random.RandomState(0))
    lane = net.get_lane(LANE)
    ego = EgoVehicle(road, lane.position(50.0, 0.0), lane.heading_at(50.0), v0_mps)
    ego.lane_index = ego.target_lane_index = LANE
    ego.target_speed, ego.dt, ego.controller, ego.speed_delta = target_mps, 1.0 / SIM_HZ, controller, 5.0
    road.vehicles.append(ego)
    return ego


def _interval(ego: EgoVehicle, decision: str | None) -> tuple[float, list[int]]:
    """Decide (None: no new decision) and run one interval: (speed change m/s, lane-change state per sub-step)."""
    if decision is not None:
        ego.decide(decision)
    v0, sides = float(ego.speed), []
    for _ in range(SUBSTEPS):
        ego.act()
        sides.append(ego.lane_change)
        ego.step(1.0 / SIM_HZ)
    return float(ego.speed) - v0, sides


@pytest.mark.parametrize("control", sorted(CONTROLLERS))
def test_idle_holds_the_current_speed_not_an_old_target(control):
    # an earlier AC left the target 5 m/s above the speed: IDLE still holds the speed the ego has
    ego = _ego(20.0, 25.0, CONTROLLERS[control]())
    changes = [_interval(ego, "IDLE")[0] for _ in range(4)]
    assert max(abs(dv) for dv in changes) <= labels.SPEED_CHANGE_MPS  # labelled IDLE, interval by interval
    assert abs(ego.speed - 20.0) < 0.3
    # ... and after accelerating, the next IDLE stops accelerating
    assert _interval(ego, "AC")[0] > labels.SPEED_CHANGE_MPS
    v = ego.speed
    assert abs(_interval(ego, "IDLE")[0]) <= labels.SPEED_CHANGE_MPS and abs(ego.speed - v) < 0.3


@pytest.mark.parametrize("control", sorted(CONTROLLERS))
def test_dc_decelerates_even_below_an_old_target(control):
    ego = _ego(15.0, 30.0, CONTROLLERS[control]())  # target far above the speed: DC from it would accelerate
    dv, _ = _interval(ego, "DC")
    assert dv < -labels.SPEED_CHANGE_MPS
    assert labels.meta_action(15.0, 15.0 + dv, dv / 0.5, [0] * SUBSTEPS) == "DC"


@pytest.mark.parametrize("control", sorted(CONTROLLERS))
@pytest.mark.parametrize("v0_mps", [3.0, 8.0, 12.0])
def test_stop_reaches_a_standstill_within_the_labels_horizon(control, v0_mps):
    ego = _ego(v0_mps, v0_mps, CONTROLLERS[control]())
    speeds = []
    for _ in range(round(labels.STOP_HORIZON_S * 2)):  # 2 s of STOP decisions
        _interval(ego, "STOP")
        speeds.append(float(ego.speed))
    assert speeds[-1] < labels.STOP_SPEED_MPS and min(speeds) >= 0.0  # stands, never reverses
    assert speeds[0] == pytest.approx(max(0.0, v0_mps - 3.0), abs=1e-6)  # at the 6 m/s² bound, no softer tail
    _interval(ego, "STOP")
    assert ego.speed == 0.0  # holds the standstill


@pytest.mark.parametrize("control", sorted(CONTROLLERS))
def test_a_repeated_lane_change_continues_the_one_under_way(control):
    ego = _ego(20.0, 20.0, CONTROLLERS[control]())
    _, sides = _interval(ego, "LCL")
    assert set(sides) == {-1} and ego.target_lane_index == ("0", "1", 0)
    for _ in range(3):  # the decision says the change continues: still one lane to the left
        _, sides = _interval(ego, "LCL")
        assert ego.target_lane_index == ("0", "1", 0)
    assert ego.lane_index == ("0", "1", 0) and ego.lane_change == 0  # settled in the new lane
    assert abs(ego.speed - 20.0) < 0.3  # the speed held through the change
    _interval(ego, "LCR")  # settled: a new decision is a new lane change
    assert ego.target_lane_index == LANE and ego.lane_change == 1


def test_the_lane_change_state_is_the_labels():
    # settling after the line is crossed still counts, until within LANE_SETTLED_M of the new centre
    assert labels.lane_change_state(0, ("a", "b", 1), ("a", "b", 0), 0.0) == -1
    assert labels.lane_change_state(-1, ("a", "b", 0), ("a", "b", 0), 1.5) == -1
    assert labels.lane_change_state(-1, ("a", "b", 0), ("a", "b", 0), 0.1) == 0
    assert labels.lane_change_state(0, ("a", "b", 0), ("a", "b", 0), 1.5) == 0  # an offset alone is no lane change
    assert labels.lane_change_state(0, ("a", "b", 1), ("b", "c", 2), 0.0) == 0  # another road: no lane change


def test_a_lane_change_from_a_standstill_pulls_out():
    ego = _ego(0.0, 0.0)
    dv, sides = _interval(ego, "LCL")
    assert dv > labels.SPEED_CHANGE_MPS and set(sides) == {-1}
    intervals = 1
    while ego.lane_change and intervals < 10:
        _interval(ego, "LCL")  # continuing at the pull-out speed
        intervals += 1
    assert ego.lane_index == ("0", "1", 0) and ego.lane_change == 0 and intervals <= 8  # in the new lane in 4 s
    assert abs(ego.speed - 5.0) < 0.3
