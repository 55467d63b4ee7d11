"""What a source says about the lanes beside the ego: whether a lane change may enter them and, when it may not,
what they are (the definitions are :mod:`workbench.agent.facts`' "adjacent lane"); and whether the ego is
changing lanes ("lane change under way")."""

from __future__ import annotations

#: why a lane of each ``LaneFacts.kind`` is not free (D's words; ``{ends}``: where an acceleration lane ends)
KIND_BLOCKED = {"acceleration": "it is the acceleration lane, which ends in {ends}",
                "oncoming": "it is the oncoming lane", "closed": "it is another road's lane, not to be entered here"}


def lane_exists(side: str, extras: dict, seen: bool = False) -> bool | None:
    """Whether the ``side`` (left | right) lane exists for a lane change (``agent.facts``): the source's
    ``adjacent_lanes``, else its lane index among ``lane_count`` lanes (0 = leftmost), else True when an object
    was ``seen`` in it, else unknown (None)."""
    given = extras.get("adjacent_lanes")
    if isinstance(given, dict) and isinstance(given.get(side), bool):
        return given[side]
    lane_id, count = extras.get("lane_id"), extras.get("lane_count")
    if isinstance(lane_id, int) and isinstance(count, int) and 0 <= lane_id < count:
        return lane_id > 0 if side == "left" else lane_id < count - 1
    if seen:
        return True
    if side == "left" and isinstance(lane_id, int) and lane_id > 0:
        return True  # highway-env counts lanes from the left
    return None


def beyond_lane_exists(side: str, extras: dict) -> bool:
    """Whether the lane two over on the ``side`` exists, from the lane index among ``lane_count`` lanes alone
    (False when the source does not give one)."""
    lane_id, count = extras.get("lane_id"), extras.get("lane_count")
    if not (isinstance(lane_id, int) and isinstance(count, int) and 0 <= lane_id < count):
        return False
    return lane_id > 1 if side == "left" else lane_id < count - 2


def lane_kind(side: str, extras: dict) -> tuple[str | None, float | None]:
    """(kind, ends_m) of the ``side`` lane from the source's ``lane_kinds`` (``agent.facts``); (None, None) for an
    ordinary lane, no lane, or a source that does not say."""
    given = (extras.get("lane_kinds") or {}).get(side) if isinstance(extras.get("lane_kinds"), dict) else None
    kind = given.get("kind") if isinstance(given, dict) else None
    if kind not in KIND_BLOCKED:
        return None, None
    ends = given.get("ends_m")
    return kind, (float(round(ends)) if isinstance(ends, (int, float)) and kind == "acceleration" else None)


def lane_change_under_way(extras: dict) -> int:
    """-1 / +1 while the frame logs a lane change to the left / right under way, else 0: the ego's own state
    (``extras["lane_change"]``, the simulator's label rule), else its target lane beside its lane on the same
    road (``lane_index`` / ``target_lane_index``; lane ids grow to the right, as highway-env counts)."""
    state = extras.get("lane_change")
    if isinstance(state, int) and not isinstance(state, bool):
        return (state > 0) - (state < 0)
    lane, target = extras.get("lane_index"), extras.get("target_lane_index")
    if not (isinstance(lane, (list, tuple)) and isinstance(target, (list, tuple)) and len(lane) == len(target) == 3):
        return 0
    if tuple(lane[:2]) != tuple(target[:2]):
        return 0
    d = int(target[2]) - int(lane[2])
    return (d > 0) - (d < 0)
