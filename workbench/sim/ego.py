"""The ego vehicle: IDM + MOBIL (expert), discrete meta-actions (teacher, runner) or direct control, always
with bounded acceleration; and the direct-control action."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from workbench.sim import ensure_headless

ensure_headless()

import numpy as np  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.graphics import VehicleGraphics  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from workbench.sim import labels  # noqa: E402

EXPERT = "EXPERT"  # decision meaning "let the ego's IDM + MOBIL drive this interval"
MAX_TARGET_SPEED_MPS = 40.0
LANE_CHANGE_MIN_SPEED_MPS = 5.0  # a lane change from (near) a standstill pulls out at this speed: it needs motion


@dataclass
class ContinuousAction:
    """A direct control for one decision interval: front-wheel angle (normalised [-1, 1], +right) and m/s²."""

    steer: float
    acceleration: float


class EgoVehicle(IDMVehicle):
    """The ego: IDM + MOBIL (expert), discrete meta-actions, or direct control, always with bounded acceleration.

    Acceleration is clipped to [-``labels.BRAKE_FULL_MPS2``, +``labels.THROTTLE_FULL_MPS2``] = [-6, +3] m/s²
    and never reverses the car. A meta-action means what the log labels it (``sim.labels``) when it is executed,
    under either low-level controller (highway-env's or ``controller``), and sets the target speed from the
    current speed v, so each decision acts in its own interval:

    * ``AC``: v + ``speed_delta`` (at most 40 m/s); ``DC``: v - ``speed_delta`` (at least 0).
    * ``IDLE``: v: the speed is held (not a target set by an earlier decision).
    * ``STOP``: braking at the 6 m/s² bound to a standstill, then holding it: from up to 12 m/s the ego stands
      within 2 s (the STOP label's horizon); no creeping tail of a speed controller.
    * ``LCL`` / ``LCR``: the neighbouring lane (as highway-env's LANE_LEFT / LANE_RIGHT), the speed held (at least
      ``LANE_CHANGE_MIN_SPEED_MPS``: pulling out from behind an obstacle needs motion). While a lane change to
      that side is under way (:attr:`lane_change`) it is continued: the target lane is kept, not moved one lane
      further. The other side aborts it (back to the lane it came from).
    """

    mode: str = "expert"
    speed_delta: float = 5.0
    keep_right_mps2: float = 0.0  # MOBIL's keep-right bias (asymmetric MOBIL): a move right needs this much less gain

    # Always drawn green, so the ego is told apart in the image (RegulatedRoad recolours and then deletes the
    # colour of yielding vehicles, which would turn an IDM ego blue like the traffic).
    @property
    def color(self) -> tuple[int, int, int]:
        return VehicleGraphics.EGO_COLOR

    @color.setter
    def color(self, value: Any) -> None:
        pass

    @color.deleter
    def color(self) -> None:
        pass

    dt: float = 0.1
    control: tuple[float, float] = (0.0, 0.0)
    # Tracks the meta-action targets (target_speed, target_lane_index) every sub-step instead of highway-env's
    # controllers: an object with ``control(vehicle, dt_s) -> (front-wheel angle rad, m/s²)``, e.g.
    # ``runner.control.PIDControl``. None: highway-env's own steering_control / speed_control.
    controller: Any = None
    # -1 / +1 while a lane change to the left / right is under way, until settled in the new lane
    # (``labels.lane_change_state``, the label's rule), updated after every sub-step's decision and at decide().
    lane_change: int = 0
    stopping: bool = False  # a STOP is being executed: full braking to a standstill

    def update_lane_change(self) -> int:
        """The lane change under way now (:attr:`lane_change`, updated from the current position)."""
        offset_m = float(self.lane.local_coordinates(self.position)[1])
        self.lane_change = labels.lane_change_state(self.lane_change, self.lane_index, self.target_lane_index, offset_m)
        return self.lane_change

    def decide(self, decision: str | ContinuousAction | None) -> None:
        """Apply one decision (at the start of a decision interval)."""
        if decision is None or decision == EXPERT:
            self.mode = "expert"
            return
        if isinstance(decision, ContinuousAction):
            self.mode = "continuous"
            self.control = (float(decision.steer) * labels.STEER_MAX_RAD, float(decision.acceleration))
            return
        self.mode = "meta"
        if decision not in ("AC", "DC", "IDLE", "STOP", "LCL", "LCR"):
            raise ValueError(f"unknown decision {decision!r}; expected one of AC, DC, LCL, LCR, IDLE, STOP, "
                             f"{EXPERT!r} or a ContinuousAction")
        v = max(float(self.speed), 0.0)
        self.stopping = decision == "STOP"
        self.target_speed = {"AC": min(MAX_TARGET_SPEED_MPS, v + self.speed_delta), "DC": max(0.0, v - self.speed_delta),
                             "STOP": 0.0, "LCL": max(v, LANE_CHANGE_MIN_SPEED_MPS),
                             "LCR": max(v, LANE_CHANGE_MIN_SPEED_MPS)}.get(decision, v)
        if decision in ("LCL", "LCR"):
            side = -1 if decision == "LCL" else 1
            if self.update_lane_change() == side:
                return  # continuing the lane change under way: the target lane stays
            _from, _to, _id = self.target_lane_index
            n = len(self.road.network.graph[_from][_to])
            lane = (_from, _to, int(np.clip(_id + side, 0, n - 1)))
            target = self.road.network.get_lane(lane)
            if target.is_reachable_from(self.position) and not getattr(target, "forbidden", False):
                self.target_lane_index = lane  # (never into the merge's ending acceleration lane)
            self.update_lane_change()

    def mobil(self, lane_index: tuple) -> bool:
        """highway-env's MOBIL, with the keep-right bias of asymmetric MOBIL (Kesting et al. 2007): changing
        to a lane on the right needs ``keep_right_mps2`` less acceleration gain, so the expert returns right
        after overtaking (real LCR decisions, not only LCL)."""
        if getattr(self.road.network.get_lane(lane_index), "forbidden", False):
            return False  # never into the merge scenario's acceleration lane, which ends
        if self.keep_right_mps2 <= 0 or lane_index[2] <= self.lane_index[2]:
            return super().mobil(lane_index)
        gain = self.LANE_CHANGE_MIN_ACC_GAIN
        self.LANE_CHANGE_MIN_ACC_GAIN = gain - self.keep_right_mps2
        try:
            return super().mobil(lane_index)
        finally:
            self.LANE_CHANGE_MIN_ACC_GAIN = gain

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        if self.mode == "expert":
            IDMVehicle.act(self)
            steer, acc = self.action["steering"], self.action["acceleration"]
        elif self.mode == "meta":
            self.follow_road()
            if self.controller is not None:
                steer, acc = self.controller.control(self, self.dt)
            else:
                steer, acc = self.steering_control(self.target_lane_index), self.speed_control(self.target_speed)
            if self.stopping:
                acc = -labels.BRAKE_FULL_MPS2  # clipped below to what stops without reversing
        else:
            self.follow_road()
            steer, acc = self.control
        acc = float(np.clip(acc, -labels.BRAKE_FULL_MPS2, labels.THROTTLE_FULL_MPS2))
        acc = max(acc, -self.speed / self.dt)  # stop, never reverse
        steer = float(np.clip(steer, -labels.STEER_MAX_RAD, labels.STEER_MAX_RAD))
        if self.speed < labels.STANDSTILL_MPS:
            steer = 0.0  # a standing car's wheel angle does nothing; no full lock held at zero speed
        Vehicle.act(self, {"steering": steer, "acceleration": acc})
        self.update_lane_change()  # after this sub-step's target lane (also MOBIL's), as the label reads it
