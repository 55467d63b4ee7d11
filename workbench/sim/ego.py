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


@dataclass
class ContinuousAction:
    """A direct control for one decision interval: front-wheel angle (normalised [-1, 1], +right) and m/s²."""

    steer: float
    acceleration: float


class EgoVehicle(IDMVehicle):
    """The ego: IDM + MOBIL (expert), discrete meta-actions, or direct control, always with bounded acceleration.

    Acceleration is clipped to [-``labels.BRAKE_FULL_MPS2``, +``labels.THROTTLE_FULL_MPS2``] = [-6, +3] m/s²
    and never reverses the car; the stock speed controller's unbounded jumps (e.g. to a target speed of 0)
    become a realistic bounded stop. Meta-actions: AC/DC change the target speed by ``speed_delta`` m/s,
    LCL/LCR pick the neighbouring lane (as highway-env's LANE_LEFT/LANE_RIGHT), IDLE keeps, STOP sets the
    target speed to 0.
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
        if decision == "AC":
            self.target_speed = min(MAX_TARGET_SPEED_MPS, max(self.target_speed, 0.0) + self.speed_delta)
        elif decision == "DC":
            self.target_speed = max(0.0, self.target_speed - self.speed_delta)
        elif decision == "STOP":
            self.target_speed = 0.0
        elif decision in ("LCL", "LCR"):
            _from, _to, _id = self.target_lane_index
            n = len(self.road.network.graph[_from][_to])
            lane = (_from, _to, int(np.clip(_id + (1 if decision == "LCR" else -1), 0, n - 1)))
            target = self.road.network.get_lane(lane)
            if target.is_reachable_from(self.position) and not getattr(target, "forbidden", False):
                self.target_lane_index = lane  # (never into the merge's ending acceleration lane)
        elif decision != "IDLE":
            raise ValueError(f"unknown decision {decision!r}; expected one of AC, DC, LCL, LCR, IDLE, STOP, "
                             f"{EXPERT!r} or a ContinuousAction")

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
        else:
            self.follow_road()
            steer, acc = self.control
        acc = float(np.clip(acc, -labels.BRAKE_FULL_MPS2, labels.THROTTLE_FULL_MPS2))
        acc = max(acc, -self.speed / self.dt)  # stop, never reverse
        steer = float(np.clip(steer, -labels.STEER_MAX_RAD, labels.STEER_MAX_RAD))
        if self.speed < labels.STANDSTILL_MPS:
            steer = 0.0  # a standing car's wheel angle does nothing; no full lock held at zero speed
        Vehicle.act(self, {"steering": steer, "acceleration": acc})
