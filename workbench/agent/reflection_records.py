"""The records of a reflection (:mod:`workbench.agent.reflection`): a corrected experience row with its
reasoning R_n, and the summary of what the replay proved over the prompt rows (:func:`verification_counts`).
"""

from __future__ import annotations

from workbench.agent.facts import facts_from_frame, fmt_mps, object_fact
from workbench.agent.facts_text import lane_sentence, lead_sentence, obstacle_sentence
from workbench.agent.memory import Experience, SourceRef
from workbench.agent.memory_config import ReflectionConfig
from workbench.agent.vocabulary import ACTION_WORDS, TRAFFIC_RULES, VRUS
from workbench.logs.schema import Episode, Frame, ego_state_vector


def seconds_text(seconds: float) -> str:
    """Seconds before the accident as the reflection prompt and its answers write them (``t-1.5s``): to 0.1 s, so
    a 2 Hz log's half seconds show and a jittered timestamp does not."""
    return f"{round(float(seconds), 1):g}"


def corrected_reasoning(f: Frame, tid: str, action: str, rule_id: str) -> tuple[str, str]:
    """(R_n, traffic-rule key): the facts D states about the object and the lanes, the rule and the decision."""
    facts = facts_from_frame(f)
    obj = next(o for o in f.objects if o.track_id == tid)
    of = object_fact(obj, f)
    speed = f"I drive at {fmt_mps(facts.ego_speed_mps)}."
    if action in ("LCL", "LCR"):
        side = "left" if action == "LCL" else "right"
        if rule_id.startswith("evade"):
            why, rule = f"In my way is {of.phrase()}. {speed} {lane_sentence(facts, side)}", "obstacle"
        else:
            why, rule = f"{of.phrase()[0].upper()}{of.phrase()[1:]}. {speed} {lane_sentence(facts, side)}", \
                "safe_lane_change"
    elif action == "IDLE":
        why = f"{of.phrase()[0].upper()}{of.phrase()[1:]}. {speed}"
        rule = "safe_lane_change" if rule_id == "abort_lane_change" else "keep_lane"
    else:
        lead = facts.lead if facts.lead is not None and facts.lead.track_id == tid else None
        if facts.obstacle is not None and facts.obstacle.track_id == tid:
            why = f"In my way is {obstacle_sentence(facts)}. {speed}"
        elif lead is not None:
            why = f"The lead vehicle is {lead_sentence(facts)}. {speed}"
        else:
            why = f"{of.phrase()[0].upper()}{of.phrase()[1:]}, at {fmt_mps(of.speed_mps)}. {speed}"
        # yield only to what D puts on a collision course; braking for anything else D states is margin
        rule = ("obstacle" if facts.obstacle is not None and facts.obstacle.track_id == tid
                else "safe_gap" if of.lane == "ego_lane" else "yield_pedestrian" if obj.category in VRUS
                else "yield_crossing" if of.conflict_ttc_s is not None else "smooth_speed")
    return f"{why} Rule: {TRAFFIC_RULES[rule]} Therefore I should {ACTION_WORDS[action]} ({action}).", rule


def correction_row(ep: Episode, split: str, e: dict, f: Frame, crash: int, tid: str | None, new: str,
                    rule_id: str, how: str, first: bool, evidence: dict) -> tuple[dict, str]:
    """(the ``corrected`` experience row, its reference-answer block)."""
    orig = e["decision"]
    # R_n reads as a reasoning about the scene itself (the fast system cannot know the future); the
    # look-back ("I chose X, which led to the accident") is the slow system's, kept in the reference answer.
    reasoning, rule = corrected_reasoning(f, tid, new, rule_id)
    note = (f"{seconds_text(e['seconds_before'])} s before a collision, I chose {orig} ({ACTION_WORDS.get(orig, orig)}), "
            f"which led to the accident; {how}.")
    answer = f"### t-{seconds_text(e['seconds_before'])}s\n## Reasoning\nReflection: {note} {reasoning}\n## Decision\n{new}"
    exp = Experience(
        id=f"{e['id']}#reflection",
        source_ref=SourceRef(ep.source, ep.episode_id, f.index, f.timestamp_us),
        description=e["description"], ego_text=e["ego_text"], reasoning=reasoning, decision=new, outcome="ok",
        origin="reflection", split=split, ego_state=[float(v) for v in ego_state_vector(f)],
        teacher={"name": "analytic", "rule": rule, "rule_id": rule_id},
        extras={"reflection_of": e["id"], "original_decision": orig, "reflection_note": note,
                "seconds_before_accident": e["seconds_before"], "earliest_avoidable": first,
                "accident_frame_index": ep.frames[crash].index, "collision_track_id": tid, **evidence})
    exp.validate()
    return {"kind": "corrected", **exp.to_dict()}, answer


def physics_how(physics: dict, rc: ReflectionConfig) -> str:
    if "required_decel_mps2" in physics:
        return (f"braking at {physics['required_decel_mps2']:.1f} m/s² (of at most {rc.max_brake_mps2:.0f}) would "
                "have avoided it")
    if "lane_free" in physics:
        return f"the free {physics['lane_free']} lane would have avoided it"
    why = physics.get("why", "")
    return why[:1].lower() + why[1:]


def after_words(rc: ReflectionConfig) -> str:
    """What drives after the corrected decision in the replay, in words."""
    return "held to the end" if rc.replay_then == "hold" else f"held {rc.replay_hold_s:g} s, then the {rc.replay_then}"


def accident_summary(prompt: dict) -> dict:
    """One accident's line of the verification table: whether it is ``avoidable`` (a queued decision avoids it
    robustly at a frame that shows the collision object), that earliest frame (its D ``stated`` the object or not:
    a facts gap when not), the first ``corrected`` frame, ``corrected_at_earliest``, and the first frame that
    avoids it robustly without showing the object (``unobserved_frame_index``)."""
    v = prompt.get("verification") or {}
    ea, ua = v.get("earliest_avoiding") or {}, v.get("unobserved_avoiding") or {}
    return {"id": prompt.get("id"), "collision_track_id": prompt.get("collision_track_id"),
            "accident_frame_index": prompt.get("accident_frame_index"), "avoidable": bool(v.get("avoidable")),
            "earliest_frame_index": ea.get("frame_index"), "earliest_seconds_before": ea.get("seconds_before"),
            "earliest_decision": ea.get("decision"), "earliest_stated": ea.get("stated"),
            "corrected_frame_index": v.get("corrected_frame_index"),
            "corrected_at_earliest": bool(v.get("corrected_at_earliest")),
            "unobserved_frame_index": ua.get("frame_index"), "fragile_frames": list(v.get("fragile_frames", [])),
            "error": v.get("error")}


def verification_counts(prompts: list[dict], per_accident: bool = False) -> dict:
    """What the replay proved over the prompt rows: written corrections ``verified`` (``unverified_written``:
    ``verify=physics`` only), physics proposals ``unverified_dropped``; accidents ``avoidable`` (a queued decision
    avoids it robustly at a frame that shows the collision object), ``corrected`` (a verified correction is
    written), ``corrected_at_earliest`` (from the earliest such frame), ``facts_gaps`` (avoidable, but that
    frame's D does not name the object), ``avoidable_unobserved`` (robustly only at frames that do not show it),
    ``unavoidable`` (no queued decision avoids it robustly) and ``not_verifiable`` (no replay, or one that does
    not reproduce the log); ``fragile_frames``: queued frames where a decision avoids it in the one replay only.
    Every value is a count, so per-episode counts add up. ``per_accident``: also each accident's line
    (:func:`accident_summary`) and ``share_corrected_at_earliest`` of the avoidable ones."""
    info = [p.get("verification") or {} for p in prompts]
    replayed = [i for i in info if i.get("mode") == "replay"]
    counts = {"accidents": len(prompts), "verified": sum(i.get("verified", 0) for i in info),
              "unverified_written": sum(i.get("unverified_written", 0) for i in info),
              "unverified_dropped": sum(i.get("unverified_dropped", 0) for i in info),
              "avoidable": sum(bool(i.get("avoidable")) for i in info),
              "corrected": sum(bool(i.get("corrected")) for i in info),
              "corrected_at_earliest": sum(bool(i.get("corrected_at_earliest")) for i in replayed),
              "facts_gaps": sum(bool(i.get("avoidable")) and not i["earliest_avoiding"]["stated"] for i in replayed),
              "avoidable_unobserved": sum(not i.get("avoidable") and bool(i.get("unobserved_avoiding"))
                                          and not i.get("error") for i in replayed),
              "unavoidable": sum(not i.get("avoidable") and not i.get("unobserved_avoiding") and not i.get("error")
                                 for i in replayed),
              "not_verifiable": sum(bool(i.get("error")) for i in replayed),
              "fragile_frames": sum(len(i.get("fragile_frames", [])) for i in replayed)}
    if per_accident:
        counts["share_corrected_at_earliest"] = (round(counts["corrected_at_earliest"] / counts["avoidable"], 3)
                                                 if counts["avoidable"] else None)
        counts["per_accident"] = [accident_summary(p) for p in prompts if (p.get("verification") or {}).get("mode")
                                  == "replay"]
    return counts
