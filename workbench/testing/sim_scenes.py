"""Hand-placed highway-env scenes for tests of paths, lanes and facts: only the ego and a few IDM cars, each
on a named lane at a distance along it, rendered once; and the frame and facts they give."""

from __future__ import annotations

from workbench.agent.facts import SceneFacts, facts_from_frame
from workbench.logs.schema import Frame
from workbench.sim.highway import HighwaySim, SimConfig
from workbench.sim.highway_scene import snapshot_frame


def placed_scene(scenario: str, ego_lane: tuple, ego_s: float, ego_speed: float, destination: str | None,
                 cars: list[tuple[tuple, float, float, str | None]]) -> tuple[HighwaySim, list]:
    """A sim with only the ego (on ``ego_lane``, ``ego_s`` m along it, ``ego_speed`` m/s, routed to
    ``destination`` or not routed) and IDM ``cars`` (lane, metres along it, speed m/s held as their target,
    destination or None). The merge keeps its end-of-lane obstacle; other scenarios have no objects. The
    caller closes the sim."""
    from highway_env.vehicle.behavior import IDMVehicle  # highway-env only where a scene is built

    sim = HighwaySim(SimConfig(scenario=scenario, image_width=64, image_height=48))
    sim.reset(0)
    road, net = sim.env.road, sim.env.road.network
    ego, lane = sim.ego, net.get_lane(ego_lane)
    ego.position, ego.heading = lane.position(ego_s, 0.0), lane.heading_at(ego_s)
    ego.lane_index = ego.target_lane_index = ego_lane
    ego.lane, ego.speed, ego.target_speed = lane, ego_speed, ego_speed
    if destination:
        ego.plan_route_to(destination)
    others = []
    for car_lane, car_s, speed, dest in cars:
        car = IDMVehicle.make_on_lane(road, car_lane, car_s, speed=speed)
        car.target_speed = speed
        if dest:
            car.plan_route_to(dest)
        others.append(car)
    road.vehicles = [ego, *others]
    if scenario != "merge":
        road.objects = []
    sim.render()
    return sim, others


def observed(sim: HighwaySim, drop: tuple[str, ...] = ()) -> tuple[Frame, SceneFacts]:
    """The scene's frame (without its image; ``drop``: extras left out) and the facts read from it."""
    frame = snapshot_frame("t", 0, 0, sim.observe(image=False))
    frame.extras = {k: v for k, v in frame.extras.items() if k not in drop}
    return frame, facts_from_frame(frame)
