"""The words the fast system and its data share: meta-actions, traffic rules, category groups, object
motions. One definition each (the DriveLM c-tag grammar is ``logs.ctags``); builders, export and the runner import them."""

from __future__ import annotations

from workbench.logs.schema import LANE_RELATIONS, META_ACTIONS

__all__ = ["ACTION_WORDS", "CONTROLS", "LANE_RELATIONS", "META_ACTIONS", "MOTIONS", "OBSTACLES",
           "TRAFFIC_ELEMENTS", "TRAFFIC_RULES", "VEHICLES", "VRUS", "category_group", "category_noun"]

#: Human-readable names of the meta-actions (``schema.META_ACTIONS``), used in prompts and reasonings.
ACTION_WORDS: dict[str, str] = {
    "AC": "accelerate", "DC": "decelerate", "LCL": "change to the left lane", "LCR": "change to the right lane",
    "IDLE": "keep the current speed and lane", "STOP": "stop",
}
assert tuple(ACTION_WORDS) == META_ACTIONS, "ACTION_WORDS must name every meta-action, in order"

#: Traffic rules a reasoning may cite (key -> the sentence used in reasonings and in the system prompts). The
#: thresholds are those of the slow system's rule table (``agent.rules``), which quotes these sentences.
TRAFFIC_RULES: dict[str, str] = {
    "keep_lane": "Keep your lane and follow the navigation command unless a hazard requires otherwise.",
    "safe_gap": "Keep a safe time gap (at least 2 s) to the vehicle ahead in your lane, and slow down when the time "
                "to collision with it is under 6 s.",
    "yield_pedestrian": "Yield to pedestrians and cyclists on or about to enter your path.",
    "yield_crossing": "Yield to vehicles crossing or entering your path at intersections and roundabouts: slow down "
                      "when one passes close to you within 5 s; stop when it is within 2 s and you can stop before "
                      "it passes, or when you are standing (0.5 m/s or less) and it is within 5 s.",
    "red_light": "Stop at a red or yellow traffic light before the stop line: slow down on the approach and brake "
                 "to a standstill once stopping short of it needs 2 m/s² or more.",
    "stop_sign": "Stop at a stop sign (brake to a standstill once stopping short of it needs 2 m/s² or more), then "
                 "proceed only when the way is clear.",
    "speed_limit": "Do not exceed the speed limit by more than 1 m/s; drive near it when the road is clear (no "
                   "vehicle ahead within a 3 s time gap or a 10 s time to collision).",
    "safe_lane_change": "Change lanes only when the target lane is clear beside and behind you.",
    "smooth_speed": "Adapt your speed smoothly to the road and the traffic flow ahead.",
    "obstacle": "Never drive into a stopped or crashed vehicle, an obstacle or a road user in your lane: pass it "
                "through a free lane while it is at least 1.5 s away, else slow down and brake to a standstill once "
                "stopping short of it needs 2 m/s² or more (braking is limited to 6 m/s²); within 10 m of it, stop "
                "and hold.",
    "overtake": "Overtake a vehicle ahead that is at least 1 m/s slower than your target speed, within a 4 s time "
                "gap and not reached within 3 s (brake for it first): on the left, else on the right, only through a lane that is free ahead and behind and better (nothing "
                "ahead there, or its vehicle ahead at least 1 m/s faster than the lead or 10 m farther).",
    "route_lane_change": "Change lanes where the route requires it (merge, exit) once the target lane is free.",
    "keep_right": "Keep to the right: return to the right lane when it is free and its vehicle ahead is at least "
                  "3 s away, or at least 2 s away and no slower than the vehicle ahead of you.",
}

# ------------------------------------------------------------------------------------ category groups
# Groups of ``schema.CATEGORIES``; ``traffic_sign`` is a traffic element but not a control (it rules nothing
# by itself), ``other`` belongs to no group.
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle", "emergency_vehicle", "motorcycle")
VRUS = ("pedestrian", "bicycle", "animal")  # vulnerable road users
CONTROLS = ("traffic_light", "stop_sign")
TRAFFIC_ELEMENTS = (*CONTROLS, "traffic_sign")
OBSTACLES = ("traffic_cone", "barrier", "debris")  # static obstacles

#: Motion classes of an object relative to ego (``scene.motion_of``).
MOTIONS = ("stationary", "same_direction", "oncoming", "crossing_left_to_right", "crossing_right_to_left", "moving",
           "unknown")

_NOUN = {"car": "car", "truck": "truck", "bus": "bus", "trailer": "trailer",
         "construction_vehicle": "construction vehicle", "emergency_vehicle": "emergency vehicle",
         "motorcycle": "motorcycle", "bicycle": "cyclist", "pedestrian": "pedestrian", "animal": "animal",
         "traffic_cone": "traffic cone", "barrier": "barrier", "debris": "piece of debris",
         "traffic_light": "traffic light", "traffic_sign": "traffic sign", "stop_sign": "stop sign",
         "other": "object"}
_GROUP = {"pedestrian": "pedestrian", "bicycle": "cyclist", "animal": "animal", "traffic_light": "traffic light",
          "stop_sign": "stop sign", "traffic_sign": "traffic sign"}


def category_noun(category: str) -> str:
    """Human noun for a category (``bicycle`` -> ``cyclist``)."""
    return _NOUN.get(category, category.replace("_", " "))


def category_group(category: str) -> str:
    """Coarse group: vehicle, pedestrian, cyclist, traffic light, stop sign, traffic sign, obstacle, animal, other."""
    if category in VEHICLES:
        return "vehicle"
    return _GROUP.get(category, "obstacle" if category in OBSTACLES else "other")
