"""The documented rules that turn simulator state into log labels: controls, meta-action, navigation command.

All rules look at one **decision interval** (0.5 s at the default 2 Hz decisions; 5 simulation sub-steps
at 10 Hz). A frame at time t is labelled with what the ego did during [t, t + interval).

Controls (``schema.Controls``)
    * ``steer`` = mean front-wheel angle over the interval / :data:`STEER_MAX_RAD` (60°, highway-env's
      ``MAX_STEERING_ANGLE``), clipped to [-1, 1]; positive = turning right (highway-env's steering angle
      increases the heading, which turns clockwise on screen, i.e. right: same sign as the schema).
    * ``throttle`` = clip(a / :data:`THROTTLE_FULL_MPS2`, 0, 1) and ``brake`` = clip(-a / :data:`BRAKE_FULL_MPS2`,
      0, 1), with a the mean commanded longitudinal acceleration (m/s²) over the interval; the ego's
      acceleration is bounded to [-BRAKE_FULL_MPS2, +THROTTLE_FULL_MPS2] = [-6, +3] m/s², so brake 1.0 is a
      physical 6 m/s² emergency stop. ``brake_on`` = a < -:data:`BRAKE_ON_MPS2`.

Meta-action (``schema.META_ACTIONS``), first rule that matches:
    1. ``STOP``: the ego comes to, or holds, a standstill: its speed at the end of the interval is below
       :data:`STOP_SPEED_MPS`, or it is decelerating (speed change < -:data:`SPEED_CHANGE_MPS`) and the
       logged speeds fall below STOP_SPEED_MPS within :data:`STOP_HORIZON_S` of the frame (recorded logs
       look ahead; the closed-loop ``Events`` label has no future and uses the first clause only). A
       deceleration that does not end in a stop is ``DC``.
    2. ``LCL`` / ``LCR``: a lane change to the left / right is under way at some sub-step: from the decision
       (the ego's target lane is a lane of the same road left / right of its lane; highway-env lane ids grow
       to the right) until the ego has settled in the new lane (within :data:`LANE_SETTLED_M` of its centre
       line). The whole lateral move is labelled (about 2 s, 4 frames at 2 Hz), not only the frames before
       the ego's reference point crosses the lane line.
    3. ``AC`` / ``DC``: speed change over the interval > +:data:`SPEED_CHANGE_MPS` / < -SPEED_CHANGE_MPS
       (0.25 m/s per 0.5 s = a mean 0.5 m/s²).
    4. ``IDLE`` otherwise.

Standstill. Below :data:`STANDSTILL_MPS` the ego's wheel angle is 0 (``EgoVehicle``): a stationary frame
has steer 0, never a full lock held at zero speed (the angle has no effect on a car that does not move).

Navigation command (``schema.NAV_COMMANDS``) comes from the **route**, never from a lane change the driver
chose (the expert's MOBIL or the teacher's LCL/LCR are discretionary: a command derived from them would put
the answer in the input):
    * On a route through a junction (roundabout, intersection): the turn (``LEFT``/``RIGHT``/``STRAIGHT``,
      from the heading change between the entry lane's end and the exit lane's start: |Δ| < 30° straight,
      a U-turn counts as LEFT) from :data:`TURN_COMMAND_DISTANCE_M` before the junction until the ego is on
      the exit road.
    * In a lane that ends (a lane drop: the next road has no lane with this id, e.g. the merge scenario's
      acceleration lane), ``CHANGE_LANE_LEFT`` / ``CHANGE_LANE_RIGHT`` towards the lanes that continue, from
      :data:`LANE_DROP_COMMAND_DISTANCE_M` before its end until the ego's lane is one that continues.
    * Otherwise ``LANE_FOLLOW``: on the plain highway scenario every lane change is discretionary, so the
      command there is always ``LANE_FOLLOW``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from workbench.logs.schema import Controls, Frame

STEER_MAX_RAD = math.pi / 3  # highway-env ControlledVehicle.MAX_STEERING_ANGLE; steer 1.0 = 60° front wheel
THROTTLE_FULL_MPS2 = 3.0  # throttle 1.0 = +3 m/s² (also the ego's acceleration bound)
BRAKE_FULL_MPS2 = 6.0  # brake 1.0 = -6 m/s² (also the ego's deceleration bound)
BRAKE_ON_MPS2 = 0.3  # a deceleration above this counts as braking
STOP_SPEED_MPS = 1.0
STOP_HORIZON_S = 2.0
SPEED_CHANGE_MPS = 0.25
STANDSTILL_MPS = 0.2  # below this the ego's wheels are straight
LANE_SETTLED_M = 0.2  # a lane change ends when the ego is this close to the new lane's centre line
TURN_COMMAND_DISTANCE_M = 40.0
LANE_DROP_COMMAND_DISTANCE_M = 150.0
STRAIGHT_TOLERANCE_RAD = math.radians(30.0)

LaneIndex = tuple[str, str, int]


def controls_from(mean_steer_rad: float, mean_accel_mps2: float) -> Controls:
    """Controls for one decision interval from the mean wheel angle (rad, +right) and acceleration (m/s²)."""
    steer = max(-1.0, min(1.0, mean_steer_rad / STEER_MAX_RAD))
    throttle = max(0.0, min(1.0, mean_accel_mps2 / THROTTLE_FULL_MPS2))
    brake = max(0.0, min(1.0, -mean_accel_mps2 / BRAKE_FULL_MPS2))
    return Controls(steer=round(steer, 6), throttle=round(throttle, 6), brake=round(brake, 6),
                    brake_on=mean_accel_mps2 < -BRAKE_ON_MPS2)


def lane_change_side(lane_index: Sequence, target_lane_index: Sequence) -> int:
    """-1 when the target lane is left of the current lane on the same road, +1 when right, else 0."""
    if tuple(lane_index[:2]) != tuple(target_lane_index[:2]):
        return 0
    d = int(target_lane_index[2]) - int(lane_index[2])
    return (d > 0) - (d < 0)


def lane_change_state(prev_side: int, lane_index: Sequence, target_lane_index: Sequence, lateral_offset_m: float) -> int:
    """-1 / +1 while a lane change to the left / right is under way (rule 2 of the module docstring), else 0:
    from the decision (the target lane beside the current one) until the ego is within :data:`LANE_SETTLED_M`
    of its lane's centre line (``lateral_offset_m``). ``prev_side``: the state one sub-step before, so that
    settling in the new lane after crossing its line still counts as the change."""
    side = lane_change_side(lane_index, target_lane_index)
    if side:
        return side
    return prev_side if prev_side and abs(lateral_offset_m) > LANE_SETTLED_M else 0


def meta_action(v_start_mps: float, v_end_mps: float, mean_accel_mps2: float, lane_change_sides: Sequence[int],
                future_min_speed_mps: float | None = None) -> str:
    """The meta-action label of one decision interval (rules in the module docstring).

    ``future_min_speed_mps``: the lowest logged speed within :data:`STOP_HORIZON_S` after the frame (None:
    unknown, as in closed loop)."""
    dv = v_end_mps - v_start_mps
    stops = future_min_speed_mps is not None and future_min_speed_mps < STOP_SPEED_MPS
    if v_end_mps < STOP_SPEED_MPS or (dv < -SPEED_CHANGE_MPS and stops):
        return "STOP"
    if any(s < 0 for s in lane_change_sides):
        return "LCL"
    if any(s > 0 for s in lane_change_sides):
        return "LCR"
    if dv > SPEED_CHANGE_MPS:
        return "AC"
    if dv < -SPEED_CHANGE_MPS:
        return "DC"
    return "IDLE"


def turn_direction(heading_change_rad: float) -> str:
    """LEFT / RIGHT / STRAIGHT from a heading change in highway-env's convention (positive = clockwise = right)."""
    d = math.atan2(math.sin(heading_change_rad), math.cos(heading_change_rad))
    if abs(d) < STRAIGHT_TOLERANCE_RAD:
        return "STRAIGHT"
    if abs(d) > math.radians(150.0):
        return "LEFT"  # a U-turn, in right-hand traffic
    return "RIGHT" if d > 0 else "LEFT"


def nav_command(*, turn: str | None = None, on_entry_road: bool = False, entry_remaining_m: float = math.inf,
                on_exit_road: bool = True, lane_drop_side: int = 0, lane_drop_remaining_m: float = math.inf) -> str:
    """The navigation command at one frame, from the route only (rules in the module docstring).

    ``lane_drop_side``: -1 / +1 when the ego's lane ends and the lanes that continue are to its left / right,
    ``lane_drop_remaining_m`` metres ahead."""
    if turn is not None and not on_exit_road and (not on_entry_road or entry_remaining_m <= TURN_COMMAND_DISTANCE_M):
        return turn
    if lane_drop_side and lane_drop_remaining_m <= LANE_DROP_COMMAND_DISTANCE_M:
        return "CHANGE_LANE_LEFT" if lane_drop_side < 0 else "CHANGE_LANE_RIGHT"
    return "LANE_FOLLOW"


def label_frame(frame: Frame, step, decision: Any, future_min_speed_mps: float | None = None) -> None:
    """Fill ``controls``, ``meta_action`` and the decision from what happened in the interval
    (``future_min_speed_mps``: the lowest speed within the STOP horizon after the frame, when known)."""
    frame.controls = controls_from(step.mean_steer_rad, step.mean_accel_mps2)
    frame.meta_action = meta_action(step.v_start_mps, step.v_end_mps, step.mean_accel_mps2,
                                    step.lane_change_sides, future_min_speed_mps)
    frame.extras["decision"] = decision if isinstance(decision, str) else {"steer": decision.steer,
                                                                          "acceleration": decision.acceleration}
    frame.extras["steer_rad"] = round(step.mean_steer_rad, 6)
    frame.extras["accel_mps2"] = round(step.mean_accel_mps2, 6)
