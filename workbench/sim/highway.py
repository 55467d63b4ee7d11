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
``Object.velocity - Ego.velocity``, the same difference ``agent.scene`` takes. An object's velocity is
its speed along its heading; the ego's includes its slip angle (the kinematic bicycle model's), so it is
exactly the ego's motion.

``Frame.extras["object_acceleration_mps2"]`` (``{track_id: m/s²}``) is each logged vehicle's longitudinal
acceleration, the one its controller applies now (< 0: braking; static objects have none).

Speed limit. ``Frame.extras["speed_limit_mps"]`` is the road's posted speed in this simulation: the speed the
expert cruises at, drawn per episode and changed mid-episode at ``TrafficParams.speed_changes`` (the same for
every policy, so a runner's log says the limit the expert would have kept).

Paths and lanes. ``Frame.extras["path_conflicts"]`` (``{track_id: {"t_s", "gap_m"}}``) says, for every crossing,
oncoming and ``other`` road user, when it comes close to the ego along both their lanes and routes (None: not within
5 s); ``Frame.extras["lane_kinds"]`` says what lies beside the ego (``lane``, ``acceleration`` with where it ends,
``oncoming``, ``closed``, ``none``). Both are defined in :mod:`workbench.sim.highway_paths`. On a lane that ends
(the merge's on-ramp and acceleration lane), ``Frame.extras["merge_side"]`` is the side (``left`` / ``right``) on
which it joins the main road (``highway_scene.merge_side``), else None.

Image. One top-down camera, ``BEV``, ego-centred and heading-up by default (``SimConfig.view``), its size by
default the scenario's (``BevView.for_scenario``: every object D names is drawn); the projection and the 2D boxes
are documented in :mod:`workbench.sim.view`.

Episode ends: collision, off-road, the end of the road, a **deadlock** (the ego has stood still for
``SimConfig.deadlock_s`` with no moving traffic ahead, crossing or oncoming within :data:`DEADLOCK_CLEAR_M` that
it could be waiting for), or **blocked**: the same standstill behind a crashed or stopped vehicle that overlaps the
ego's route, with no lane of its road beside it to go round by (a wreck across a junction's path). Stopping there
is what a driver does; the episode ends, and it is not a failure of the policy.

Layout: the settings (:class:`SimConfig`, :class:`EpisodeParams`) are in :mod:`workbench.sim.highway_config`,
the snapshot / record types and the scene-to-frame conversion in :mod:`workbench.sim.highway_scene`; every
name stays importable from here.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

from workbench.sim import ensure_headless

ensure_headless()

import numpy as np  # noqa: E402
from highway_env.envs import HighwayEnv, IntersectionEnv, MergeEnv, RoundaboutEnv  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from workbench.sim import labels  # noqa: E402
from workbench.sim.ego import EXPERT, ContinuousAction, EgoVehicle  # noqa: E402, F401 (re-exported)
from workbench.sim.highway_config import _SCENARIO_RANGES as _SCENARIO_RANGES  # noqa: E402
from workbench.sim.highway_config import RAMP_START_M as RAMP_START_M  # noqa: E402
from workbench.sim.highway_config import EpisodeParams as EpisodeParams  # noqa: E402
from workbench.sim.highway_config import SimConfig as SimConfig  # noqa: E402
from workbench.sim.highway_paths import ASSESSED, lane_kinds, path_conflicts, route_blocked  # noqa: E402
from workbench.sim.highway_scene import BOX_HEIGHT_M as BOX_HEIGHT_M  # noqa: E402
from workbench.sim.highway_scene import CAMERA as CAMERA  # noqa: E402
from workbench.sim.highway_scene import Snapshot as Snapshot  # noqa: E402
from workbench.sim.highway_scene import StepRecord as StepRecord  # noqa: E402
from workbench.sim.highway_scene import _wrap as _wrap  # noqa: E402
from workbench.sim.highway_scene import (  # noqa: E402
    adjacent_lanes,
    ego_state,
    lane_relation,
    merge_side,
    road_objects,
    route_command,
)
from workbench.sim.view import BevView  # noqa: E402

HARD_BRAKE_RANGE_M = 50.0  # a hard-braking leader is chosen only this close ahead
HARD_BRAKE_HOLD_S = 3.0  # a hard-braking leader waits this long once stopped, then drives off
LEADER_STOPPED_MPS = 0.5  # the hard-braking leader counts as stopped below this speed
MERGE_SPACING_M = 15.0  # extra merge traffic is placed at least this far from every vehicle
KEEP_RIGHT_MPS2 = 1.0  # the expert's keep-right bias on multi-lane roads (highway, merge, roundabout ring)
DEADLOCK_CLEAR_M = 30.0  # a stop is required while moving traffic ahead / crossing / oncoming is this close

# The intersection scenario overwrites these IDMVehicle *class* attributes; restore them before every reset
# so an episode's traffic never depends on which scenario ran before it in the same worker.
_IDM_DEFAULTS = {k: getattr(IDMVehicle, k) for k in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}

_ENV_CLASSES = {"highway": HighwayEnv, "merge": MergeEnv, "roundabout": RoundaboutEnv, "intersection": IntersectionEnv}


class HighwaySim:
    """One highway-env scenario with the :class:`EgoVehicle` swapped in. ``reset(seed)``, ``observe()``, ``advance()``."""

    def __init__(self, config: SimConfig):
        config.validate()
        self.cfg = config

        self.speed_limit_mps = 0.0  # set by reset()
        # the scenario's camera: by default the ego view covers every object D names (sim.view)
        self.view = BevView.for_scenario(config.view, config.scenario, width=config.image_width,
                                         height=config.image_height, pixels_per_metre=config.pixels_per_metre,
                                         centering=config.centering)
        self.centering = self.view.centering
        env_config = {
            "simulation_frequency": config.sim_hz, "policy_frequency": config.policy_hz, **self.view.env_config(),
            "offscreen_rendering": True, "show_trajectories": False, "render_agent": False,
        }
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
        self._lane_change = 0  # side of the lane change under way (-1 left, +1 right), until settled
        self._stopped_s = 0.0  # how long the ego has stood still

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
        if p.ramp_start_m is not None:
            self._place_on_ramp(old, p.ramp_start_m)
        ego = EgoVehicle.create_from(old)
        ego.speed_delta = p.speed_delta
        ego.dt = 1.0 / self.cfg.sim_hz
        ego.target_speed = p.ego_target_speed
        # The posted speed of the road: what the expert cruises at, changed mid-episode at ``speed_changes``.
        self.speed_limit_mps = float(p.ego_target_speed)
        if p.lane_change_gain is not None:
            ego.LANE_CHANGE_MIN_ACC_GAIN = p.lane_change_gain
        if self.cfg.scenario != "intersection":
            ego.keep_right_mps2 = KEEP_RIGHT_MPS2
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
        self._lane_change, self._stopped_s = 0, 0.0
        self._setup_route(ego)

    def _place_on_ramp(self, vehicle: Any, along_m: float) -> None:
        """Move the (stock) ego onto the merge scenario's on-ramp, ``along_m`` metres from its start, at 22 m/s:
        it then has to merge left before the acceleration lane ends (the route's forced lane change)."""
        lane_index = ("j", "k", 0)
        lane = self.env.road.network.get_lane(lane_index)
        vehicle.position = lane.position(along_m, 0.0)
        vehicle.heading = lane.heading_at(along_m)
        vehicle.speed = 22.0
        vehicle.lane_index = vehicle.target_lane_index = lane_index
        vehicle.lane = lane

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
        """The camera image, H×W×3 uint8 RGB (:mod:`workbench.sim.view`). highway-env's surface is read as RGB
        bytes in one call instead of ``env.render()``'s transposed copy (about 1 ms less per frame)."""
        import pygame

        env = self.env
        if env.viewer is None:
            env.render()  # creates the viewer and draws
        else:
            env.viewer.display()
        surf = env.viewer.sim_surface
        w, h = surf.get_size()
        return self.view.image(env, np.frombuffer(pygame.image.tobytes(surf, "RGB"), np.uint8).reshape(h, w, 3))

    def track_id(self, obj: Any) -> str:
        """A stable id per road object, in order of first sight (deterministic; the dict keeps the object alive)."""
        key = id(obj)
        if key not in self._track_ids:
            prefix = "o" if not isinstance(obj, Vehicle) else "v"
            self._track_ids[key] = (obj, f"{prefix}{len(self._track_ids)}")
        return self._track_ids[key][1]

    def pixel_box(self, obj: Any) -> tuple[float, float, float, float]:
        """The unclipped xyxy pixel box of ``obj``'s drawn rectangle in the camera image."""
        return self.view.pixel_box(self.env, obj)

    def observe(self, *, image: bool = True) -> Snapshot:
        """Render and read the current state (call before :meth:`advance`)."""
        if not image and self.env.viewer is None:
            raise RuntimeError("observe(image=False) needs render() first: 2D boxes use the renderer's transform")
        img = self.render() if image else np.zeros((0, 0, 3), np.uint8)
        ego = self.ego
        extras = {
            "scenario": self.cfg.scenario, "lane_index": [str(ego.lane_index[0]), str(ego.lane_index[1]), int(ego.lane_index[2])],
            "target_lane_index": [str(ego.target_lane_index[0]), str(ego.target_lane_index[1]), int(ego.target_lane_index[2])],
            "lane_id": int(ego.lane_index[2]), "target_lane_id": int(ego.target_lane_index[2]),
            # lanes of the ego's road (ids 0 = leftmost .. lane_count - 1), so a rule knows which neighbours exist
            "lane_count": len(self.env.road.network.graph[ego.lane_index[0]][ego.lane_index[1]]),
            "adjacent_lanes": adjacent_lanes(ego, self.env.road.network),
            "target_speed_mps": round(float(ego.target_speed), 4), "sim_time_s": round(self.step_index / self.cfg.policy_hz, 6),
        }
        origin = self.view.origin(self.env)
        if origin is not None:
            extras["bev_origin"] = [round(origin[0], 4), round(origin[1], 4)]
        extras["speed_limit_mps"] = round(self.speed_limit_mps, 4)
        state = ego_state(ego)
        objects, extras["object_relative_velocity"], extras["object_acceleration_mps2"] = road_objects(
            self.env.road, ego, state.velocity, radius_m=self.cfg.object_radius_m,
            image_size=(self.view.width, self.view.height), step_index=self.step_index,
            track_id=self.track_id, pixel_box=self.pixel_box)
        # Predicted conflicts along the lanes' paths and the kinds of the lanes beside the ego (highway_paths).
        # A vehicle two lanes over on the ego's own road drives parallel to it: nothing to predict.
        logged = {o.track_id: o.lane_relation for o in objects}
        others = [(tid, obj) for obj, tid in self._track_ids.values() if logged.get(tid) in ASSESSED
                  and not (logged[tid] == "other" and tuple(getattr(obj, "lane_index", ())[:2]) == ego.lane_index[:2])]
        extras["path_conflicts"] = path_conflicts(ego, others, self.env.road.network, self.speed_limit_mps)
        # -1 / +1 while a lane change is under way (the ego's own state, the label's rule): at 2 Hz the ego crosses
        # the line within one interval, so the lanes alone cannot tell a policy that a change is still going on
        extras["lane_change"] = int(ego.update_lane_change())
        extras["lane_kinds"] = lane_kinds(ego, self.env.road.network)
        extras["merge_side"] = merge_side(ego, self.env.road.network)
        command = route_command(ego, self.env.road.network, self._turn, self._entry_road, self._exit_road)
        return Snapshot(image=img, ego=state, objects=objects, crashed=bool(ego.crashed),
                        off_road=not ego.on_road, command=command, extras=extras)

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
            sides.append(self._lane_change_side())
            road.step(dt)
            self.env.steps += 1
        self.env.time += 1.0 / self.cfg.policy_hz
        if self.cfg.scenario == "intersection":
            self.env._clear_vehicles()
            self.env._spawn_vehicle(spawn_probability=self.env.config["spawn_probability"])
        self.step_index += 1
        lane = ego.lane
        net = road.network
        near_end = lane.local_coordinates(ego.position)[0] >= lane.length - 5.0
        # The end of a road with no successor, or of the route's exit road (the intersection's network loops
        # on into the oncoming lane: an ego driving on would U-turn off the road at full lock).
        road_end = near_end and (not net.graph.get(ego.lane_index[1]) or tuple(ego.lane_index[:2]) == self._exit_road)
        self._stopped_s = self._stopped_s + 1.0 / self.cfg.policy_hz if ego.speed < labels.STOP_SPEED_MPS else 0.0
        stuck = self._stopped_s >= self.cfg.deadlock_s and not self._stop_required()
        blocked = stuck and self._route_blocked()
        return StepRecord(mean_steer_rad=float(np.mean(steer)), mean_accel_mps2=float(np.mean(acc)), v_start_mps=v0,
                          v_end_mps=float(ego.speed), lane_change_sides=sides, road_end=bool(road_end),
                          deadlock=bool(stuck and not blocked), blocked=bool(blocked))

    def _lane_change_side(self) -> int:
        """-1 / +1 while a lane change to the left / right is under way: from the decision (target lane beside
        the current one) until the ego is within ``labels.LANE_SETTLED_M`` of the new lane's centre line."""
        ego = self.ego
        side = labels.lane_change_side(ego.lane_index, ego.target_lane_index)
        if side:
            self._lane_change = side
        elif self._lane_change:
            if abs(ego.lane.local_coordinates(ego.position)[1]) <= labels.LANE_SETTLED_M:
                self._lane_change = 0
        return side or self._lane_change

    def _stop_required(self) -> bool:
        """Whether moving traffic the stopped ego may be waiting for is near: ahead in its lane, crossing or
        oncoming, within ``DEADLOCK_CLEAR_M`` (crashed and standing cars are nothing to wait for)."""
        ego = self.ego
        for v in self.env.road.vehicles:
            if v is ego or v.crashed or v.speed < LEADER_STOPPED_MPS:
                continue
            if np.linalg.norm(v.position - ego.position) > DEADLOCK_CLEAR_M:
                continue
            rel = lane_relation(ego, v)
            ahead = float((v.position - ego.position) @ np.array([math.cos(ego.heading), math.sin(ego.heading)])) > 0
            if rel in ("crossing", "oncoming") or (rel == "ego_lane" and ahead):
                return True
        return False

    def _route_blocked(self) -> bool:
        """A standing vehicle within ``DEADLOCK_CLEAR_M`` overlaps the ego's route with no lane beside it to go
        round by (:func:`~workbench.sim.highway_paths.route_blocked`): stopping there is right, not a deadlock."""
        ego = self.ego
        standing = [v for v in self.env.road.vehicles if v is not ego and (v.crashed or v.speed < LEADER_STOPPED_MPS)
                    and np.linalg.norm(v.position - ego.position) <= DEADLOCK_CLEAR_M]
        return route_blocked(ego, standing, self.env.road.network, DEADLOCK_CLEAR_M)

    def episode_extras(self) -> dict[str, Any]:
        """Metadata for the episode's ``episode.json``: parameters, units, image scale and orientation."""
        return {
            "scenario": self.cfg.scenario, "params": asdict(self.params) if self.params else None,
            "decision_hz": self.cfg.policy_hz, "simulation_hz": self.cfg.sim_hz,
            "cameras": {CAMERA: self.view.describe()},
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
