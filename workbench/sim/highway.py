"""highway-env scenarios, the bounded-acceleration ego vehicle, and one simulation you observe and advance.

Coordinates. highway-env's world has x to the right (east) and **y down** on screen, with headings
clockwise-positive. The workbench's world (``Frame.ego.position``/``heading``) is right-handed and
counter-clockwise positive, so ``world = (x, -y, 0)`` and ``heading = -h``. The ego frame is x forward,
y left: for an offset d in highway-env coordinates, ``forward = d·(cos h, sin h)`` and
``left = d·(sin h, -cos h)``.

Objects. ``Object.box.center`` is the position relative to the ego, in the ego frame (m); ``Object.velocity``
is, as the schema defines it, the object's own velocity expressed in the ego frame (a car driving alongside
at the ego's speed has velocity (v, 0)). The velocity relative to the ego (object velocity minus ego
velocity, ego frame, m/s; that car: about (0, 0)) is logged per frame in
``Frame.extras["object_relative_velocity"]`` as ``{track_id: [forward, left]}``, for every logged object:
``Object.velocity - Ego.velocity``, the same difference ``runtime.scene`` takes. An object's velocity is
its speed along its heading; the ego's includes its slip angle (the kinematic bicycle model's), so it is
exactly the ego's motion.

Speed limit. ``Frame.extras["speed_limit_mps"]`` is the road's posted speed in this simulation: the speed the
expert cruises at, drawn per episode and changed mid-episode at ``TrafficParams.speed_changes`` (the same for
every policy, so a runner's log says the limit the expert would have kept).

Image. One top-down camera, ``BEV``: the highway-env render, **north-up and world-aligned** (not rotated
with the ego), image x = highway-env x, image y = highway-env y; ``SimConfig.pixels_per_metre`` pixels per
metre; the ego is drawn at ``centering`` of the image (fractions of width, height). A world point (x, y)
projects to ``u = (x - ox) * s``, ``v = (y - oy) * s`` with (ox, oy) the view origin logged per frame as
``extras.bev_origin`` (highway-env coordinates, metres). Object boxes use the renderer's own transform
(vehicle centres truncated to whole pixels, headings under 2° drawn unrotated), so a logged 2D box covers
the vehicle's drawn rectangle to within a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from workbench.errors import ConfigError
from workbench.sim import SCENARIOS, ensure_headless

ensure_headless()

import numpy as np  # noqa: E402
from highway_env.envs import HighwayEnv, IntersectionEnv, MergeEnv, RoundaboutEnv  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.graphics import VehicleGraphics  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from workbench.sim import labels  # noqa: E402

CAMERA = "BEV"
BOX_HEIGHT_M = 1.5  # nominal object height: highway-env is 2D
EXPERT = "EXPERT"  # decision meaning "let the ego's IDM + MOBIL drive this interval"
MAX_TARGET_SPEED_MPS = 40.0
HARD_BRAKE_RANGE_M = 50.0  # a hard-braking leader is chosen only this close ahead
HARD_BRAKE_HOLD_S = 3.0  # a hard-braking leader waits this long once stopped, then drives off
LEADER_STOPPED_MPS = 0.5  # the hard-braking leader counts as stopped below this speed
MERGE_SPACING_M = 15.0  # extra merge traffic is placed at least this far from every vehicle

# The intersection scenario overwrites these IDMVehicle *class* attributes; restore them before every reset
# so an episode's traffic never depends on which scenario ran before it in the same worker.
_IDM_DEFAULTS = {k: getattr(IDMVehicle, k) for k in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}

_ENV_CLASSES = {"highway": HighwayEnv, "merge": MergeEnv, "roundabout": RoundaboutEnv, "intersection": IntersectionEnv}

# Per-scenario ranges the episode parameters are drawn from (speeds m/s). Diversity knobs, chosen so the
# highway / merge labels are not mostly IDLE: traffic density; ego target speeds mostly above the traffic's
# (23-25 m/s at reset), so the expert overtakes or brakes behind slower cars; 1-3 mid-episode target-speed
# changes in every scenario (AC / DC segments); the ego's MOBIL minimum acceleration gain (``lane_change_gain``, m/s²; stock
# 0.2, lower changes lane more eagerly); and hard-braking leaders (``SimConfig.hard_brake_prob``).
_SCENARIO_RANGES: dict[str, dict[str, Any]] = {
    "highway": {"vehicles": (8, 24), "density": (0.8, 1.6), "target_speed": (20.0, 32.0), "speed_delta": 5.0,
                "lanes": (3, 4), "lane_change_gain": (0.02, 0.2)},
    # merge: vehicles = other vehicles at reset, the stock 4 plus extras placed along the main road
    "merge": {"vehicles": (4, 10), "density": None, "target_speed": (20.0, 32.0), "speed_delta": 5.0,
              "lane_change_gain": (0.02, 0.2)},
    "roundabout": {"vehicles": None, "density": None, "target_speed": (5.0, 12.0), "speed_delta": 2.5,
                   "destinations": ("exs", "nxs", "wxs")},
    "intersection": {"vehicles": (4, 12), "density": None, "target_speed": (5.0, 12.0), "speed_delta": 2.5,
                     "destinations": ("o1", "o2", "o3")},
}


@dataclass
class SimConfig:
    """One simulated episode's settings (the per-episode traffic is drawn from the episode seed)."""

    scenario: str = "highway"  # highway | merge | roundabout | intersection
    steps: int = 40  # decision steps (frames) per episode, at most; an episode ends early on crash / off-road / road end
    policy_hz: int = 2  # decisions (= logged frames) per second
    sim_hz: int = 10  # simulation sub-steps per second
    image_width: int = 640  # px
    image_height: int = 360  # px
    pixels_per_metre: float = 5.5
    centering: tuple[float, float] | None = None  # ego position in the image (fractions); None: per scenario
    vehicles: int | None = None  # other vehicles at reset; None: drawn per episode (highway, merge, intersection)
    hard_brake_prob: float = 0.5  # chance an episode has its lead vehicle brake to a stop (highway, merge)
    object_radius_m: float = 60.0  # objects logged within this distance of the ego
    image_ext: str = ".png"

    def validate(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ConfigError(f"sim.scenario {self.scenario!r} is not one of {SCENARIOS}")
        if self.steps < 1:
            raise ConfigError(f"sim.steps must be >= 1, got {self.steps}")
        if self.policy_hz < 1 or self.sim_hz < 1 or self.sim_hz % self.policy_hz:
            raise ConfigError(f"sim.sim_hz ({self.sim_hz}) must be a positive multiple of sim.policy_hz ({self.policy_hz})")
        if self.image_width < 16 or self.image_height < 16:
            raise ConfigError(f"sim image {self.image_width}x{self.image_height} is too small (>= 16 px each)")
        if self.pixels_per_metre <= 0:
            raise ConfigError(f"sim.pixels_per_metre must be > 0, got {self.pixels_per_metre}")
        if not 0.0 <= self.hard_brake_prob <= 1.0:
            raise ConfigError(f"sim.hard_brake_prob {self.hard_brake_prob} is outside [0, 1]")
        if self.image_ext not in (".png", ".jpg"):
            raise ConfigError(f"sim.image_ext must be .png or .jpg, got {self.image_ext!r}")

    @property
    def substeps(self) -> int:
        return self.sim_hz // self.policy_hz


@dataclass
class EpisodeParams:
    """The traffic of one episode, drawn from its seed (logged in the episode's extras)."""

    seed: int
    vehicles: int | None
    density: float | None
    lanes: int | None
    ego_target_speed: float  # m/s
    speed_delta: float  # m/s per AC / DC decision
    destination: str | None
    hard_brake_step: int | None  # from this decision step, the first vehicle ahead of the ego brakes to a stop
    speed_changes: list[tuple[int, float]] = field(default_factory=list)  # (step, new expert target speed m/s)
    lane_change_gain: float | None = None  # the ego's MOBIL LANE_CHANGE_MIN_ACC_GAIN (m/s²); None: stock 0.2

    @classmethod
    def draw(cls, cfg: SimConfig, seed: int) -> EpisodeParams:
        rng = np.random.default_rng(seed)
        r = _SCENARIO_RANGES[cfg.scenario]
        vehicles = cfg.vehicles
        if vehicles is None and r["vehicles"] is not None:
            vehicles = int(rng.integers(r["vehicles"][0], r["vehicles"][1] + 1))
        density = float(rng.uniform(*r["density"])) if r.get("density") else None
        lanes = int(rng.integers(r["lanes"][0], r["lanes"][1] + 1)) if r.get("lanes") else None
        target = float(rng.uniform(*r["target_speed"]))
        dest = str(rng.choice(r["destinations"])) if r.get("destinations") else None
        hard = None
        if cfg.scenario in ("highway", "merge") and rng.uniform() < cfg.hard_brake_prob and cfg.steps > 4:
            hard = int(rng.integers(2, max(3, cfg.steps // 2)))
        # Speed-limit changes mid-episode give the expert real AC / DC segments besides car following.
        changes = []
        if cfg.steps >= 8:
            for _ in range(int(rng.integers(1, 4))):
                changes.append((int(rng.integers(2, cfg.steps)), round(float(rng.uniform(*r["target_speed"])), 3)))
        gain = round(float(rng.uniform(*r["lane_change_gain"])), 4) if r.get("lane_change_gain") else None
        return cls(seed=seed, vehicles=vehicles, density=density, lanes=lanes, ego_target_speed=round(target, 3),
                   speed_delta=float(r["speed_delta"]), destination=dest, hard_brake_step=hard,
                   speed_changes=sorted(changes), lane_change_gain=gain)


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
            if self.road.network.get_lane(lane).is_reachable_from(self.position):
                self.target_lane_index = lane
        elif decision != "IDLE":
            raise ValueError(f"unknown decision {decision!r}; expected one of AC, DC, LCL, LCR, IDLE, STOP, "
                             f"{EXPERT!r} or a ContinuousAction")

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        if self.mode == "expert":
            IDMVehicle.act(self)
            steer, acc = self.action["steering"], self.action["acceleration"]
        elif self.mode == "meta":
            self.follow_road()
            steer, acc = self.steering_control(self.target_lane_index), self.speed_control(self.target_speed)
        else:
            self.follow_road()
            steer, acc = self.control
        acc = float(np.clip(acc, -labels.BRAKE_FULL_MPS2, labels.THROTTLE_FULL_MPS2))
        acc = max(acc, -self.speed / self.dt)  # stop, never reverse
        steer = float(np.clip(steer, -labels.STEER_MAX_RAD, labels.STEER_MAX_RAD))
        Vehicle.act(self, {"steering": steer, "acceleration": acc})


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass
class Snapshot:
    """What the logger sees at one decision time (before the decision is applied)."""

    image: np.ndarray  # H×W×3 uint8 RGB
    ego: dict[str, Any]  # schema Ego fields
    objects: list[dict[str, Any]]  # schema Object dicts
    crashed: bool
    off_road: bool
    command: str
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass
class StepRecord:
    """What the ego did over one decision interval."""

    mean_steer_rad: float
    mean_accel_mps2: float
    v_start_mps: float
    v_end_mps: float
    lane_change_sides: list[int]
    road_end: bool  # the ego reached the end of a road with no successor


class HighwaySim:
    """One highway-env scenario with the :class:`EgoVehicle` swapped in. ``reset(seed)``, ``observe()``, ``advance()``."""

    def __init__(self, config: SimConfig):
        config.validate()
        self.cfg = config
        self.speed_limit_mps = 0.0  # set by reset()
        centering = config.centering or ((0.3, 0.5) if config.scenario in ("highway", "merge") else (0.5, 0.5))
        env_config = {
            "simulation_frequency": config.sim_hz, "policy_frequency": config.policy_hz,
            "screen_width": config.image_width, "screen_height": config.image_height,
            "scaling": config.pixels_per_metre, "centering_position": list(centering),
            "offscreen_rendering": True, "show_trajectories": False, "render_agent": False,
        }
        self.centering = tuple(float(c) for c in centering)
        self.env = _ENV_CLASSES[config.scenario](config=env_config, render_mode="rgb_array")
        self.params: EpisodeParams | None = None
        self.step_index = 0
        self._track_ids: dict[int, tuple[Any, str]] = {}
        self._turn: str | None = None
        self._entry_road: tuple[str, str] | None = None
        self._exit_road: tuple[str, str] | None = None
        self._leader = None
        self._leader_done = False
        self._leader_resume: tuple[float, bool] = (0.0, True)
        self._leader_stopped_at: int | None = None

    # -- episode set-up -------------------------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        """Start an episode: traffic drawn from ``seed`` (exactly reproducible)."""
        for k, v in _IDM_DEFAULTS.items():
            setattr(IDMVehicle, k, v)
        p = EpisodeParams.draw(self.cfg, seed)
        self.params = p
        extra: dict[str, Any] = {}
        if self.cfg.scenario == "highway":
            extra = {"vehicles_count": p.vehicles, "vehicles_density": p.density, "lanes_count": p.lanes,
                     "duration": 10_000}
        elif self.cfg.scenario == "intersection":
            extra = {"initial_vehicle_count": p.vehicles, "destination": p.destination, "duration": 10_000}
        self.env.configure(extra)
        self.env.reset(seed=int(seed) % 2**32)
        old = self.env.vehicle
        ego = EgoVehicle.create_from(old)
        ego.speed_delta = p.speed_delta
        ego.dt = 1.0 / self.cfg.sim_hz
        ego.target_speed = p.ego_target_speed
        # The posted speed of the road: what the expert cruises at, changed mid-episode at ``speed_changes``.
        self.speed_limit_mps = float(p.ego_target_speed)
        if p.lane_change_gain is not None:
            ego.LANE_CHANGE_MIN_ACC_GAIN = p.lane_change_gain
        if self.cfg.scenario == "roundabout" and p.destination:
            ego.plan_route_to(p.destination)
        road = self.env.road
        road.vehicles[road.vehicles.index(old)] = ego
        if self.cfg.scenario == "merge" and p.vehicles is not None:
            self._add_merge_traffic(p.vehicles - (len(road.vehicles) - 1), seed)
        self.env.controlled_vehicles = [ego]
        self.step_index = 0
        self._track_ids = {}
        self._leader, self._leader_done, self._leader_stopped_at = None, False, None
        self._setup_route(ego)

    def _add_merge_traffic(self, count: int, seed: int) -> None:
        """Extra IDM cars on the merge scenario's two-lane main road (stock: 3 cars and 1 merging), from the
        episode seed's own stream, at least ``MERGE_SPACING_M`` from every vehicle, 18-30 m/s."""
        from highway_env import utils

        road = self.env.road
        cls = utils.class_from_path(self.env.config["other_vehicles_type"])
        rng = np.random.default_rng([int(seed), 1])
        for _ in range(max(0, count)):
            for _try in range(20):
                lane = road.network.get_lane(("a", "b", int(rng.integers(2))))
                pos = lane.position(float(rng.uniform(0.0, lane.length - 10.0)), 0.0)
                speed = float(rng.uniform(18.0, 30.0))
                if all(np.linalg.norm(v.position - pos) >= MERGE_SPACING_M for v in road.vehicles):
                    road.vehicles.append(cls(road, pos, speed=speed))
                    break

    def _setup_route(self, ego: EgoVehicle) -> None:
        self._turn = self._entry_road = self._exit_road = None
        route = ego.route
        if not route or len(route) < 2 or self.cfg.scenario not in ("roundabout", "intersection"):
            return
        net = self.env.road.network
        first = net.get_lane((route[0][0], route[0][1], route[0][2] or 0))
        last = net.get_lane((route[-1][0], route[-1][1], route[-1][2] or 0))
        self._turn = labels.turn_direction(last.heading_at(0.0) - first.heading_at(first.length))
        self._entry_road, self._exit_road = tuple(route[0][:2]), tuple(route[-1][:2])

    @property
    def ego(self) -> EgoVehicle:
        return self.env.vehicle

    # -- observation ----------------------------------------------------------------------------------------
    def render(self) -> np.ndarray:
        """The top-down image, H×W×3 uint8 RGB (read-only); pixel-identical to ``env.render()``, but read
        from the surface as RGB bytes in one call instead of a transposed copy (about 1 ms less per frame)."""
        import pygame

        env = self.env
        if env.viewer is None:
            env.render()  # creates the viewer and draws
        else:
            env.viewer.display()
        surf = env.viewer.sim_surface
        w, h = surf.get_size()
        return np.frombuffer(pygame.image.tobytes(surf, "RGB"), np.uint8).reshape(h, w, 3)

    def _ego_state(self) -> dict[str, Any]:
        v = self.ego
        h = float(v.heading)
        beta = math.atan(0.5 * math.tan(float(v.action["steering"])))
        yaw_rate_cw = v.speed * math.sin(beta) / (v.LENGTH / 2)
        return {"position": (float(v.position[0]), -float(v.position[1]), 0.0), "heading": _wrap(-h),
                "speed": abs(float(v.speed)),
                "velocity": (float(v.speed * math.cos(beta)), float(-v.speed * math.sin(beta))),
                "acceleration": (float(v.action["acceleration"]), float(v.speed * -yaw_rate_cw)),
                "yaw_rate": float(-yaw_rate_cw)}

    def track_id(self, obj: Any) -> str:
        """A stable id per road object, in order of first sight (deterministic; the dict keeps the object alive)."""
        key = id(obj)
        if key not in self._track_ids:
            prefix = "o" if not isinstance(obj, Vehicle) else "v"
            self._track_ids[key] = (obj, f"{prefix}{len(self._track_ids)}")
        return self._track_ids[key][1]

    def pixel_box(self, obj: Any) -> tuple[float, float, float, float]:
        """The unclipped xyxy pixel box of ``obj``'s drawn rectangle, with the renderer's transform."""
        surf = self.env.viewer.sim_surface
        cx, cy = surf.pos2pix(obj.position[0], obj.position[1])
        h = obj.heading if abs(obj.heading) > 2 * math.pi / 180 else 0.0
        s = surf.scaling
        c, sn = abs(math.cos(h)), abs(math.sin(h))
        ex = (obj.LENGTH / 2 * c + obj.WIDTH / 2 * sn) * s
        ey = (obj.LENGTH / 2 * sn + obj.WIDTH / 2 * c) * s
        return (cx - ex, cy - ey, cx + ex, cy + ey)

    def _lane_relation(self, obj: Any) -> str:
        ego = self.ego
        dh = abs(_wrap(float(obj.heading) - float(ego.heading)))
        if dh > math.radians(135):
            return "oncoming"
        if dh > math.radians(45):
            return "crossing"
        lane = ego.lane
        _, lat = lane.local_coordinates(obj.position)
        w = lane.width_at(lane.local_coordinates(ego.position)[0])
        if abs(lat) <= w / 2:
            return "ego_lane"
        if -1.5 * w <= lat < -w / 2:
            return "left_lane"
        if w / 2 < lat <= 1.5 * w:
            return "right_lane"
        return "other"

    def _objects(self, ego_velocity: tuple[float, float]) -> tuple[list[dict[str, Any]], dict[str, list[float]]]:
        """Schema ``Object`` dicts of the road objects within ``object_radius_m``, and their velocities
        relative to the ego (``track_id -> [forward, left]`` m/s, minus ``ego_velocity``: the logged
        ``Ego.velocity``, ego frame; see the module docstring)."""
        from workbench.logs.categories import HIGHWAY, map_category

        ego = self.ego
        h = float(ego.heading)
        ego_vel = np.asarray(ego_velocity, dtype=float)
        rel: dict[str, list[float]] = {}
        fwd = np.array([math.cos(h), math.sin(h)])
        left = np.array([math.sin(h), -math.cos(h)])
        width, height = self.cfg.image_width, self.cfg.image_height
        out = []
        road = self.env.road
        for obj in [*road.vehicles, *road.objects]:
            if obj is ego:
                continue
            tid = self.track_id(obj)  # assigned even when far, so ids do not depend on the radius
            d = np.asarray(obj.position, dtype=float) - np.asarray(ego.position, dtype=float)
            dist = float(np.hypot(*d))
            if dist > self.cfg.object_radius_m:
                continue
            # The nearest highway-env base class with an entry (a subclass of IDMVehicle is a car); none: LogError.
            name = next((c.__name__ for c in type(obj).__mro__ if c.__name__ in HIGHWAY), type(obj).__name__)
            category = map_category("highway", name, record=f"step {self.step_index}", field="objects.category")
            speed = float(getattr(obj, "speed", 0.0))
            vel = speed * np.array([math.cos(obj.heading), math.sin(obj.heading)])
            vel_ego = np.array([float(vel @ fwd), float(vel @ left)])
            rel[tid] = [round(float(v), 4) for v in vel_ego - ego_vel]
            x1, y1, x2, y2 = self.pixel_box(obj)
            full = (x2 - x1) * (y2 - y1)
            # Round before testing, so a sliver that rounds to zero width is not logged as an empty box.
            cx1, cy1 = round(max(0.0, x1), 2), round(max(0.0, y1), 2)
            cx2, cy2 = round(min(float(width), x2), 2), round(min(float(height), y2), 2)
            boxes = {}
            if cx2 > cx1 and cy2 > cy1 and full > 0:
                boxes[CAMERA] = {"xyxy": [cx1, cy1, cx2, cy2],
                                 "visibility": min(1.0, round((cx2 - cx1) * (cy2 - cy1) / full, 4)), "depth": None}
            attrs = ["vehicle.moving" if speed > 0.5 else "vehicle.stopped"] if isinstance(obj, Vehicle) else []
            if getattr(obj, "crashed", False):
                attrs.append("vehicle.crashed")
            out.append({
                "track_id": tid, "category": category, "source_category": type(obj).__name__,
                "box": {"center": [round(float(d @ fwd), 4), round(float(d @ left), 4), BOX_HEIGHT_M / 2],
                        "size": [float(obj.LENGTH), float(obj.WIDTH), BOX_HEIGHT_M],
                        "yaw": round(_wrap(-(float(obj.heading) - h)), 6)},
                "velocity": [round(float(v), 4) for v in vel_ego],
                "attributes": attrs, "boxes_2d": boxes, "distance": round(dist, 4),
                "lane_relation": self._lane_relation(obj),
            })
        return out, rel

    def _command(self) -> str:
        ego = self.ego
        li, ti = ego.lane_index, ego.target_lane_index
        if self._turn is None:
            return labels.nav_command(li, ti)
        on_entry = tuple(li[:2]) == self._entry_road
        remaining = ego.lane.length - ego.lane.local_coordinates(ego.position)[0] if on_entry else math.inf
        return labels.nav_command(li, ti, turn=self._turn, on_entry_road=on_entry, entry_remaining_m=remaining,
                                  on_exit_road=tuple(li[:2]) == self._exit_road)

    def observe(self, *, image: bool = True) -> Snapshot:
        """Render and read the current state (call before :meth:`advance`)."""
        if not image and self.env.viewer is None:
            raise RuntimeError("observe(image=False) needs render() first: 2D boxes use the renderer's transform")
        img = self.render() if image else np.zeros((0, 0, 3), np.uint8)
        ego = self.ego
        origin = self.env.viewer.sim_surface.origin if self.env.viewer is not None else np.zeros(2)
        extras = {
            "scenario": self.cfg.scenario, "lane_index": [str(ego.lane_index[0]), str(ego.lane_index[1]), int(ego.lane_index[2])],
            "target_lane_index": [str(ego.target_lane_index[0]), str(ego.target_lane_index[1]), int(ego.target_lane_index[2])],
            "lane_id": int(ego.lane_index[2]), "target_lane_id": int(ego.target_lane_index[2]),
            "target_speed_mps": round(float(ego.target_speed), 4), "sim_time_s": round(self.step_index / self.cfg.policy_hz, 6),
            "bev_origin": [round(float(origin[0]), 4), round(float(origin[1]), 4)],
            "speed_limit_mps": round(self.speed_limit_mps, 4),
        }
        ego_state = self._ego_state()
        objects, extras["object_relative_velocity"] = self._objects(ego_state["velocity"])
        return Snapshot(image=img, ego=ego_state, objects=objects, crashed=bool(ego.crashed),
                        off_road=not ego.on_road, command=self._command(), extras=extras)

    # -- dynamics -------------------------------------------------------------------------------------------
    def _maybe_hard_brake(self) -> None:
        """From ``hard_brake_step`` on, the first time a vehicle is ahead in the ego's lane (within
        ``HARD_BRAKE_RANGE_M``), it brakes to a stop (IDM, up to its ACC_MAX of 6 m/s²) and stays in lane; an
        expert ego then keeps its lane too, so the episode has a real emergency stop rather than an overtake."""
        p = self.params
        if self._leader is not None:
            self._maybe_release_leader()
            return
        if p is None or p.hard_brake_step is None or self._leader_done or self.step_index < p.hard_brake_step:
            return
        ego = self.ego
        front, _ = self.env.road.neighbour_vehicles(ego, ego.lane_index)
        if front is None or not hasattr(front, "target_speed"):
            return
        if ego.lane_distance_to(front) > HARD_BRAKE_RANGE_M:
            return
        self._leader_resume = (float(front.target_speed), bool(front.enable_lane_change))
        self._leader_stopped_at = None
        front.target_speed = 0.0
        front.enable_lane_change = False
        ego.enable_lane_change = False  # only affects the expert (MOBIL); meta / continuous actions still steer
        self._leader = front

    def _maybe_release_leader(self) -> None:
        """``HARD_BRAKE_HOLD_S`` after the braking leader has stopped, it drives off again (and the ego may
        change lanes again), so a hard-braking episode is brake, stop, wait, go rather than stopped to the end."""
        leader = self._leader
        if self._leader_stopped_at is None:
            if leader.speed < LEADER_STOPPED_MPS:
                self._leader_stopped_at = self.step_index
            return
        if (self.step_index - self._leader_stopped_at) / self.cfg.policy_hz >= HARD_BRAKE_HOLD_S:
            leader.target_speed, leader.enable_lane_change = self._leader_resume
            self.ego.enable_lane_change = True
            self._leader, self._leader_done = None, True

    def advance(self, decision: str | ContinuousAction | None) -> StepRecord:
        """Apply ``decision`` and simulate one decision interval (``substeps`` sub-steps)."""
        ego = self.ego
        self._maybe_hard_brake()
        v0 = float(ego.speed)
        ego.decide(decision)
        for step, speed in self.params.speed_changes if self.params else []:
            if step == self.step_index:
                self.speed_limit_mps = float(speed)
                if ego.mode == "expert":
                    ego.target_speed = speed
        steer, acc, sides = [], [], []
        dt = 1.0 / self.cfg.sim_hz
        road = self.env.road
        for _ in range(self.cfg.substeps):
            road.act()
            steer.append(float(ego.action["steering"]))
            acc.append(float(ego.action["acceleration"]))
            sides.append(labels.lane_change_side(ego.lane_index, ego.target_lane_index))
            road.step(dt)
            self.env.steps += 1
        self.env.time += 1.0 / self.cfg.policy_hz
        if self.cfg.scenario == "intersection":
            self.env._clear_vehicles()
            self.env._spawn_vehicle(spawn_probability=self.env.config["spawn_probability"])
        self.step_index += 1
        lane = ego.lane
        net = road.network
        road_end = (not net.graph.get(ego.lane_index[1])) and lane.local_coordinates(ego.position)[0] >= lane.length - 5.0
        return StepRecord(mean_steer_rad=float(np.mean(steer)), mean_accel_mps2=float(np.mean(acc)), v_start_mps=v0,
                          v_end_mps=float(ego.speed), lane_change_sides=sides, road_end=bool(road_end))

    def episode_extras(self) -> dict[str, Any]:
        """Metadata for the episode's ``episode.json``: parameters, units, image scale and orientation."""
        from dataclasses import asdict

        return {
            "scenario": self.cfg.scenario, "params": asdict(self.params) if self.params else None,
            "decision_hz": self.cfg.policy_hz, "simulation_hz": self.cfg.sim_hz,
            "cameras": {CAMERA: {"kind": "top-down render", "pixels_per_metre": self.cfg.pixels_per_metre,
                                 "width": self.cfg.image_width, "height": self.cfg.image_height,
                                 "orientation": "north-up, world-aligned: image x = highway-env x, image y = highway-env y "
                                                "(= -world y); not rotated with the ego",
                                 "ego_centering": list(self.centering),
                                 "projection": "u = (x - bev_origin[0]) * pixels_per_metre, v = (y - bev_origin[1]) * "
                                               "pixels_per_metre, x/y in highway-env coordinates (world x, -world y)"}},
            "controls": {"steer_max_rad": labels.STEER_MAX_RAD, "throttle_full_mps2": labels.THROTTLE_FULL_MPS2,
                         "brake_full_mps2": labels.BRAKE_FULL_MPS2, "brake_on_mps2": labels.BRAKE_ON_MPS2},
            "coordinates": "world = (highway x, -highway y, 0), heading = -highway heading (CCW+); ego frame x forward, "
                           "y left; objects[].velocity = the object's own velocity expressed in the ego frame; "
                           "extras.object_relative_velocity[track_id] = object velocity - ego velocity, in the ego "
                           "frame (m/s)",
            "box_height_m": BOX_HEIGHT_M,
        }

    def close(self) -> None:
        self.env.close()
