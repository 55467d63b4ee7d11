"""Low-level control for ``control=pid``: two PID controllers that track the targets a meta-action sets.

The meta-action -> target mapping is the simulator ego's own (``sim.ego.EgoVehicle.decide``), shared by both
controllers so a decision means the same under either: the **target speed** is set from the current speed v,
AC / DC = v +/- ``speed_delta`` m/s (5 on highway and merge, 2.5 in the roundabout and intersection) within
[0, 40] m/s, IDLE, LCL and LCR hold v (a lane change at least 5 m/s); LCL / LCR = the neighbouring lane as the
**target lane** (a repeat continues the change under way), IDLE keeps it. STOP brakes at the 6 m/s² bound to a
standstill under either controller (the ego overrides the longitudinal output), so it stops within 2 s from up
to 12 m/s. What differs is how the targets are tracked, once per simulation sub-step (10 Hz):

* ``control=highway`` (default): highway-env's ``ControlledVehicle`` controllers, a P speed controller
  (1/0.6 s) and a cascaded lateral-position -> heading -> steering P controller.
* ``control=pid`` (:class:`PIDControl`): the paper's PID controllers.

  - **Longitudinal**: error = target speed - speed (m/s) -> acceleration (m/s²), gains 1.95 / 0.05 / 0.2; the
    derivative acts on the measured speed (no kick when a decision steps the target), and the integral restarts
    with each new target speed (an IDLE holds the speed it was decided at, not that plus the old integral).
  - **Lateral**: error = the angle (rad) between the heading and the direction to a look-ahead point on the
    target lane's centre line, ``max(min_lookahead_m, lookahead_s * speed)`` ahead (CARLA's lateral PID form)
    -> normalised steering [-1, 1] (x 60° front-wheel angle), gains 1.0 / 0.05 / 0.

Both outputs are clipped to the ego's bounds ([-6, +3] m/s², [-1, 1] steering); the integral has anti-windup
(it is clamped, and frozen while the output saturates in the error's direction). The gains are the issue's
(the LeapVAD paper's); CARLA's ``LocalPlanner`` uses the same two sets the other way round (lateral
1.95 / 0.05 / 0.2, longitudinal 1.0 / 0.05 / 0), set ``pid.*`` to compare.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from workbench.errors import ConfigError

STEER_MAX_RAD = math.pi / 3  # = sim.labels.STEER_MAX_RAD (highway-env's MAX_STEERING_ANGLE): steer 1.0
ACCEL_MAX_MPS2 = 3.0  # = sim.labels.THROTTLE_FULL_MPS2, the ego's bounds
DECEL_MAX_MPS2 = 6.0  # = sim.labels.BRAKE_FULL_MPS2


@dataclass
class Gains:
    kp: float
    ki: float
    kd: float
    integral_limit: float  # |ki * integral| at most this (output units)


@dataclass
class PIDConfig:
    """``pid.*`` settings of ``workbench drive`` (used with ``control=pid``); flat, so ``pid.lon_kp=1.0`` works."""

    lon_kp: float = 1.95  # speed error (m/s) -> acceleration (m/s²)
    lon_ki: float = 0.05
    lon_kd: float = 0.2
    lon_integral_limit_mps2: float = 1.5  # the integral term's share of the acceleration, at most
    lat_kp: float = 1.0  # heading error to the look-ahead point (rad) -> normalised steering [-1, 1]
    lat_ki: float = 0.05
    lat_kd: float = 0.0
    lat_integral_limit: float = 0.2  # the integral term's share of the normalised steering, at most
    # The look-ahead point: this many seconds of travel ahead, at least min_lookahead_m. Short enough that a lane
    # change takes about as long as under highway-env's controller (the rule table's timing assumes it): with
    # 1.0 s / 10 m the teacher drove into 6 of 40 seeds against 2 (highway) and 3 (these values).
    lookahead_s: float = 0.5
    min_lookahead_m: float = 6.0

    @property
    def longitudinal(self) -> Gains:
        return Gains(self.lon_kp, self.lon_ki, self.lon_kd, self.lon_integral_limit_mps2)

    @property
    def lateral(self) -> Gains:
        return Gains(self.lat_kp, self.lat_ki, self.lat_kd, self.lat_integral_limit)

    def validate(self) -> None:
        bad = [n for n in ("lon_kp", "lon_ki", "lon_kd", "lon_integral_limit_mps2", "lat_kp", "lat_ki", "lat_kd",
                           "lat_integral_limit", "lookahead_s") if getattr(self, n) < 0]
        if bad or self.min_lookahead_m <= 0:
            raise ConfigError(f"pid: {', '.join(bad) or 'min_lookahead_m'} must be >= 0 (min_lookahead_m > 0)")


class PID:
    """u = kp e + ki ∫e dt + kd ė, clipped to [lo, hi], with a clamped integral frozen while saturated."""

    def __init__(self, gains: Gains, lo: float, hi: float):
        self.g, self.lo, self.hi = gains, lo, hi
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.prev_error: float | None = None

    def step(self, error: float, dt_s: float, rate: float | None = None) -> float:
        """One update over ``dt_s``; ``rate``: dė/dt when known (derivative on measurement), else the finite
        difference of the error (0 on the first call)."""
        g = self.g
        if rate is None:
            rate = 0.0 if self.prev_error is None else (error - self.prev_error) / dt_s
        self.prev_error = error
        unsat = g.kp * error + g.ki * self.integral + g.kd * rate
        saturated_up, saturated_down = unsat >= self.hi and error > 0, unsat <= self.lo and error < 0
        if g.ki > 0 and not (saturated_up or saturated_down):
            limit = g.integral_limit / g.ki
            self.integral = max(-limit, min(limit, self.integral + error * dt_s))
        u = g.kp * error + g.ki * self.integral + g.kd * rate
        return max(self.lo, min(self.hi, u))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class PIDControl:
    """The ``controller`` of ``sim.ego.EgoVehicle`` for ``control=pid``: ``control(vehicle, dt_s)`` -> (front-wheel
    angle rad, acceleration m/s²) towards ``vehicle.target_speed`` and the centre of ``vehicle.target_lane_index``.
    """

    def __init__(self, cfg: PIDConfig | None = None):
        self.cfg = cfg or PIDConfig()
        self.speed = PID(self.cfg.longitudinal, -DECEL_MAX_MPS2, ACCEL_MAX_MPS2)
        self.steer = PID(self.cfg.lateral, -1.0, 1.0)
        self._prev_speed: float | None = None
        self._lane = None
        self._target_mps: float | None = None

    def reset(self) -> None:
        """A new episode (a new ego)."""
        self.speed.reset()
        self.steer.reset()
        self._prev_speed, self._lane, self._target_mps = None, None, None

    def heading_error(self, vehicle) -> float:
        """Angle (rad, + towards higher heading = right in highway-env) from the heading to the look-ahead point."""
        lane = vehicle.road.network.get_lane(vehicle.target_lane_index)
        s_m = lane.local_coordinates(vehicle.position)[0]
        ahead_m = max(self.cfg.min_lookahead_m, self.cfg.lookahead_s * max(float(vehicle.speed), 0.0))
        tx, ty = lane.position(s_m + ahead_m, 0.0)
        return _wrap(math.atan2(ty - vehicle.position[1], tx - vehicle.position[0]) - float(vehicle.heading))

    def control(self, vehicle, dt_s: float) -> tuple[float, float]:
        if vehicle.target_lane_index != self._lane:  # a new target lane: no integral carried over from the old
            self.steer.reset()
            self._lane = vehicle.target_lane_index
        if vehicle.target_speed != self._target_mps:  # a new target speed: no integral carried over from the old
            self.speed.reset()
            self._target_mps = vehicle.target_speed
        v = float(vehicle.speed)
        # derivative on measurement: d(target - v)/dt = -dv/dt while the target holds
        rate = None if self._prev_speed is None else -(v - self._prev_speed) / dt_s
        self._prev_speed = v
        acc = self.speed.step(float(vehicle.target_speed) - v, dt_s, rate if rate is not None else 0.0)
        steer = self.steer.step(self.heading_error(vehicle), dt_s)
        return steer * STEER_MAX_RAD, acc
