"""Reflection examples: from a log with an accident, the slow system's reflection prompt and corrected memories.

For the first crashed frame of an episode (``Frame.crashed``) at time t_c:

1. **Queue**: the last ``m`` (10) frames before it at ``hz`` (1 Hz): for k = m .. 1 the latest frame at or before
   t_c - k/hz (frames before the log starts are left out), each with its D / R / S. D/R/S are the agent's own
   when the frame carries them (``extras[description_key]``, ``extras["reasoning"]``, ``extras["decision"]``, as
   the closed-loop runner logs them), else those of the memory bank built from the same frame.
2. **Prompt** (a) for the slow system: a ``messages`` list (system + user) that lists the queue, names the
   collision and asks which decisions were wrong and what the corrected reasoning and decision are, plus a
   ``reference`` answer from the analytic correction below.
3. **Corrected memories** (b) R_n / S_n, analytic, checked against the physics: the collision object is
   ``extras["collision_track_id"]`` of the crash frame, else the object marked ``vehicle.crashed`` there, else the
   nearest one. For each queued frame where that object is seen (:func:`avoiding_action`):

   * it is ahead: **braking** is tested on the logged future. The ego brakes at a constant a from this frame
     (v t - a t²/2, never reversing); the object moves as logged up to the crash (its positions projected on the
     ego's heading of this frame) and stands at its crash position afterwards. ``required_decel`` is the least a
     that keeps a positive bumper gap throughout; braking avoids the accident only when it is within
     ``max_brake_mps2`` (6 m/s², the simulator's bound): a STOP at 25 m/s with the obstacle closer than the
     54 m it takes is no correction. The correction is ``STOP`` when the object stands (stopped / crashed in this
     frame, or slower than 0.5 m/s just before the crash) — the ego must come to a standstill behind it — else
     ``DC``. A **lane change** (left first, as in the rule table) avoids it when the object is in the ego lane,
     that lane is free (``agent.facts``) and the object is at least the rule table's ``evade_min_time_s`` away;
     it is preferred to braking, like the table's ``evade_*`` rows.
   * it is ahead but outside the ego lane: braking only when D states it on a collision course (crossing /
     oncoming with a close approach), the same test; an original LCL/LCR towards its lane -> ``IDLE``.
   * it is beside or behind: an original LCL/LCR towards its side -> ``IDLE`` (abort the change); rear-ended while
     braking with the follower inside its ``follower_headway_s`` -> ``IDLE`` (:func:`safe_action`).

   Corrections are written from the **earliest** queued frame at which an avoiding action exists on (the first
   carries ``extras["earliest_avoidable"]``), for each frame whose original decision differs. Frames where no
   action would have avoided it get none, and the prompt's ``reference`` says so. R_n states only facts D holds
   (the fact sentences of ``agent.facts``), the traffic rule and the decision — present tense, no mention of
   the later collision; the physics (required deceleration) is in ``extras["reflection_physics"]`` and in the
   reference's look-back note. It is an ``Experience`` with ``origin="reflection"``, ``outcome="ok"``, id
   ``<original id>#reflection`` and ``extras`` naming the original decision, the accident frame and the seconds
   before it.

4. **Proof by replay** (``reflection.verify=replay``, the default): a correction is written only when the
   counterfactual replay of the episode (the caller's ``verify``, built from ``workbench.sim.replay``: the
   logged decisions up to the frame, the correction there, held ``replay_hold_s``, then ``replay_then``, to
   the crash time plus ``replay_margin_s``) avoids the accident while the logged decision, replayed the same
   way, does not (:func:`~workbench.agent.reflection_actions.replay_search`: the physics' proposal above
   first, then ``replay_candidates``). Every queued frame is replayed, oldest first; only frames where D states
   the collision object are corrected. The record carries the evidence (``extras["replay"]``), the prompt row
   a ``verification`` summary (:func:`verification_counts` adds them up); an accident is called unavoidable
   only when no replayed decision avoids it. ``verify=physics`` keeps the physics alone, for logs no simulator
   can replay (records marked ``verified: False``).

The queue entry of a frame is the agent's own D / R / S when it logged a reasoning with its decision; else the
bank's D, with the decision that was executed (the frame's logged policy decision, else its ``meta_action``, else
the expert label the bank recorded) and the
bank's R when the bank's S is that decision, else a sentence saying no reasoning was logged. A queue shorter than
``m`` (the episode starts less than m seconds before the accident) says so in the prompt row
(``queue_note``).
"""

from __future__ import annotations

import os
from pathlib import Path

from workbench.agent.experiences import experience_id, frame_request, make_experience
from workbench.agent.facts import facts_from_frame, fmt_mps, object_fact
from workbench.agent.facts_text import lane_sentence, lead_sentence, obstacle_sentence
from workbench.agent.labels import label_episode
from workbench.agent.memory import Experience, SourceRef
from workbench.agent.memory_config import MemoryConfig, ReflectionConfig
from workbench.agent.prompts import rules_text
from workbench.agent.reflection_actions import _CAUTION as _CAUTION
from workbench.agent.reflection_actions import _EGO_HALF_LENGTH_M as _EGO_HALF_LENGTH_M
from workbench.agent.reflection_actions import Verify as Verify
from workbench.agent.reflection_actions import _clearance as _clearance
from workbench.agent.reflection_actions import _ego_travel as _ego_travel
from workbench.agent.reflection_actions import _keep_cautious as _keep_cautious
from workbench.agent.reflection_actions import _object_track as _object_track
from workbench.agent.reflection_actions import _stated as _stated
from workbench.agent.reflection_actions import _world_xy as _world_xy
from workbench.agent.reflection_actions import avoiding_action as avoiding_action
from workbench.agent.reflection_actions import braking_avoids as braking_avoids
from workbench.agent.reflection_actions import collision_object as collision_object
from workbench.agent.reflection_actions import replay_search as replay_search
from workbench.agent.reflection_actions import required_decel as required_decel
from workbench.agent.reflection_actions import safe_action as safe_action
from workbench.agent.teachers import Teacher
from workbench.agent.vocabulary import ACTION_WORDS, META_ACTIONS, TRAFFIC_RULES, VRUS
from workbench.fileio import write_jsonl_atomic
from workbench.logs.schema import Episode, Frame, Object, ego_state_vector

REFLECTION_SYSTEM_PROMPT = (
    "You are the slow system (the reflective, heuristic process) of an autonomous driving agent. The fast system "
    "made the decisions below, one per second, and the car then had an accident. Find the decisions that led to "
    "the accident and correct them. Traffic rules:\n" + rules_text() +
    f"\nActions: {', '.join(META_ACTIONS)}.\nFor every wrong decision answer:\n### t-<seconds>s\n"
    "## Reasoning\n<corrected reasoning>\n## Decision\n<ACTION>")


def accident_queue(frames: list[Frame], crash_index: int, m: int = 10, hz: float = 1.0) -> list[int]:
    """Positions in ``frames`` of the queue before ``frames[crash_index]`` (oldest first, no repeats)."""
    t_c = frames[crash_index].timestamp_us
    out: list[int] = []
    j = 0
    for k in range(m, 0, -1):
        target = t_c - int(round(k / hz * 1e6))
        if target < frames[0].timestamp_us:
            continue
        while j + 1 < crash_index and frames[j + 1].timestamp_us <= target:
            j += 1
        if frames[j].timestamp_us <= target and (not out or out[-1] != j):
            out.append(j)
    return out


def _corrected_reasoning(f: Frame, tid: str, action: str, rule_id: str) -> tuple[str, str]:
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


def _queue_entry(frame: Frame, row: dict | None, cfg: MemoryConfig) -> dict:
    """D / R / S of a queued frame (module docstring: the agent's own when it logged a reasoning, else the bank's
    D and R with the executed decision)."""
    rc = cfg.reflection
    d = frame.extras.get(cfg.description_key)
    r = frame.extras.get(rc.reasoning_key)
    s = frame.extras.get(rc.decision_key)
    executed = s if isinstance(s, str) and s in META_ACTIONS else frame.meta_action
    if isinstance(s, str) and s in META_ACTIONS and isinstance(r, str) and r.strip():
        return {"id": row["id"] if row else None, "description": d if isinstance(d, str) else (row or {}).get("description", ""),
                "ego_text": (row or {}).get("ego_text", ""), "reasoning": r, "decision": s, "agent": True}
    if row is None:
        return {}
    executed = executed or row.get("expert_action")
    if executed is None or executed == row["decision"]:
        return {"id": row["id"], "description": row["description"], "ego_text": row["ego_text"],
                "reasoning": row["reasoning"], "decision": row["decision"], "agent": False}
    who = "the driving policy" if isinstance(s, str) and s in META_ACTIONS else "the expert driver"
    return {"id": row["id"], "description": row["description"], "ego_text": row["ego_text"],
            "reasoning": f"No reasoning was logged: {who} chose {executed} ({ACTION_WORDS[executed]}).",
            "decision": executed, "agent": False, "teacher_decision": row["decision"]}


def _queue(ep: Episode, dataset: str, split: str, cfg: MemoryConfig, rows_by_index: dict[int, dict],
           teacher: Teacher, crash: int) -> list[tuple[int, dict]]:
    """(position in ``ep.frames``, entry) of each queued frame before ``frames[crash]``; frames the bank skipped
    (``stride``) are described here with ``teacher`` unless the agent logged its own R and S."""
    rc = cfg.reflection
    frames = ep.frames
    experts = None
    entries = []
    for j in accident_queue(frames, crash, rc.m, rc.hz):
        f = frames[j]
        row = rows_by_index.get(f.index)
        r = f.extras.get(rc.reasoning_key)
        agent_logged = f.extras.get(rc.decision_key) in META_ACTIONS and isinstance(r, str) and bool(r.strip())
        if row is None and not agent_logged:
            experts = experts or label_episode(frames, cfg.labels)
            req, origin = frame_request(f, experience_id(dataset, ep.episode_id, f.index), cfg, experts[j])
            row = make_experience(req, teacher.teach([req])[0], f, source=ep.source, split=split,
                                  teacher_name=teacher.name, description_origin=origin,
                                  expert_action=experts[j]).to_dict()
        e = _queue_entry(f, row, cfg)
        if not e:
            continue
        e.update(frame_index=f.index, seconds_before=round((frames[crash].timestamp_us - f.timestamp_us) / 1e6, 3))
        if e.get("id") is None:
            e["id"] = experience_id(dataset, ep.episode_id, f.index)
        e["ego_text"] = e["ego_text"] or (row or {}).get("ego_text", "")
        entries.append((j, e))
    return entries


def _correction_row(ep: Episode, split: str, e: dict, f: Frame, crash: int, tid: str | None, new: str,
                    rule_id: str, how: str, first: bool, evidence: dict, rc: ReflectionConfig) -> tuple[dict, str]:
    """(the ``corrected`` experience row, its reference-answer block)."""
    orig = e["decision"]
    # R_n reads as a reasoning about the scene itself (the fast system cannot know the future); the
    # look-back ("I chose X, which led to the accident") is the slow system's, kept in the reference answer.
    reasoning, rule = _corrected_reasoning(f, tid, new, rule_id)
    note = (f"{e['seconds_before']:.0f} s before a collision, I chose {orig} ({ACTION_WORDS.get(orig, orig)}), "
            f"which led to the accident; {how}.")
    answer = f"### t-{e['seconds_before']:.0f}s\n## Reasoning\nReflection: {note} {reasoning}\n## Decision\n{new}"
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


def _physics_how(physics: dict, rc: ReflectionConfig) -> str:
    if "required_decel_mps2" in physics:
        return (f"braking at {physics['required_decel_mps2']:.1f} m/s² (of at most {rc.max_brake_mps2:.0f}) would "
                "have avoided it")
    if "lane_free" in physics:
        return f"the free {physics['lane_free']} lane would have avoided it"
    why = physics.get("why", "")
    return why[:1].lower() + why[1:]


def _physics_corrections(ep: Episode, split: str, entries: list[tuple[int, dict]], crash: int, tid: str | None,
                         rc: ReflectionConfig) -> tuple[list[dict], list[str], dict]:
    """Corrections checked against the logged future alone (``verify=physics``), each marked unverified."""
    out, answers, first_j = [], [], None
    for j, e in entries:
        found = avoiding_action(ep.frames, j, crash, tid, e["decision"], rc)
        if found is None:
            continue
        first_j = j if first_j is None else first_j
        new, rule_id, physics = found
        if new == e["decision"]:
            continue
        row, answer = _correction_row(ep, split, e, ep.frames[j], crash, tid, new, rule_id, _physics_how(physics, rc),
                                      j == first_j, {"reflection_physics": physics, "verified": False}, rc)
        out.append(row)
        answers.append(answer)
    return out, answers, {"mode": "physics", "avoidable": first_j is not None, "corrected": bool(out), "verified": 0,
                          "unverified_written": len(out), "unverified_dropped": 0}


def _replay_corrections(ep: Episode, split: str, entries: list[tuple[int, dict]], crash: int, tid: str | None,
                        rc: ReflectionConfig, verify: Verify | None) -> tuple[list[dict], list[str], dict]:
    """Corrections the counterfactual replay proves (``verify=replay``): at each queued frame where D states
    the collision object and the logged decision (held, then ``replay_then``) still collides, the first
    candidate whose replay avoids the accident. The physics' proposals the replay does not confirm, or that
    cannot be replayed, are counted (``unverified_dropped``) and not written."""
    frames = ep.frames
    out, answers, evidence = [], [], []
    info = {"mode": "replay", "corrected": False, "verified": 0, "unverified_dropped": 0, "error": None,
            "earliest_frame_index": None, "earliest_avoiding": None, "then": rc.replay_then,
            "hold_s": rc.replay_hold_s}
    for j, e in entries:
        proposal = avoiding_action(frames, j, crash, tid, e["decision"], rc)
        proposed = proposal is not None and proposal[0] != e["decision"]
        if verify is None or info["error"]:
            info["unverified_dropped"] += int(proposed)
            continue
        res = replay_search(frames, j, crash, tid, e["decision"], rc, verify)
        evidence.append({k: v for k, v in res.items() if k != "found"} | {"found": res["found"] and res["found"][0]})
        if res["error"]:
            info["error"] = res["error"]
            info["unverified_dropped"] += int(proposed)
            continue
        if res["found"] is not None and info["earliest_avoiding"] is None:
            info["earliest_avoiding"] = {"frame_index": frames[j].index, "seconds_before": e["seconds_before"],
                                         "decision": res["found"][0], "stated": res["stated"]}
        if res["found"] is None or not res["stated"]:
            info["unverified_dropped"] += int(proposed)
            continue
        new, rule_id, outcome = res["found"]
        first = not info["corrected"]
        info["corrected"] = True
        info["earliest_frame_index"] = info["earliest_frame_index"] if not first else frames[j].index
        replay = {"frame_index": frames[j].index, "decision": new, "collided": outcome["collided"],
                  "min_gap_m": outcome.get("min_gap_m"), "frames": outcome.get("frames"), "end": outcome.get("end"),
                  "then": rc.replay_then, "hold_s": rc.replay_hold_s,
                  "control": res["control"] | {"decision": e["decision"]}}
        gap = outcome.get("min_gap_m")
        how = (f"replayed with {new} here ({_after(rc)}), the ego does not collide"
               + (f" and keeps at least {gap:.1f} m from it" if gap is not None else ""))
        extras = {"replay": replay, "verified": True}
        if proposal is not None and "required_decel_mps2" in proposal[2]:
            extras["reflection_physics"] = proposal[2]
        row, answer = _correction_row(ep, split, e, frames[j], crash, tid, new, rule_id, how, first, extras, rc)
        out.append(row)
        answers.append(answer)
        info["verified"] += 1
    info["avoidable"] = info["earliest_avoiding"] is not None
    info["corrected_at_earliest"] = info["corrected"] and \
        info["earliest_frame_index"] == info["earliest_avoiding"]["frame_index"]
    info["frames"] = evidence
    return out, answers, info


def _after(rc: ReflectionConfig) -> str:
    """What drives after the corrected decision in the replay, in words."""
    return "held to the end" if rc.replay_then == "hold" else f"held {rc.replay_hold_s:g} s, then the {rc.replay_then}"


def reflect_episode(ep: Episode, dataset: str, split: str, cfg: MemoryConfig, rows_by_index: dict[int, dict],
                    teacher: Teacher, verify: Verify | None = None) -> list[dict]:
    """Reflection rows of an episode with an accident: one ``prompt`` row and ``corrected`` experience rows.

    ``rows_by_index`` maps frame index -> the bank row (``Experience.to_dict()``) made from it; queued frames the
    bank skipped (``stride``) are described here with ``teacher``. ``verify``: the episode's counterfactual
    replay (``reflection_actions.Verify``); with ``reflection.verify=replay`` and no ``verify`` nothing is
    written. The prompt row's ``verification`` says what was proven.
    """
    rc = cfg.reflection
    frames = ep.frames
    crash = next((i for i, f in enumerate(frames) if f.crashed), None)
    if crash is None:
        return []
    obj = collision_object(frames[crash])
    tid = None if obj is None else obj.track_id
    entries = _queue(ep, dataset, split, cfg, rows_by_index, teacher, crash)
    if rc.verify == "physics":
        out, answers, info = _physics_corrections(ep, split, entries, crash, tid, rc)
    else:
        out, answers, info = _replay_corrections(ep, split, entries, crash, tid, rc, verify)
        if verify is None:
            info["error"] = "no replay of this episode"
    return [_prompt_row(ep, dataset, split, crash, tid, obj, entries, answers, rc, info), *out]


def _prompt_row(ep: Episode, dataset: str, split: str, crash: int, tid: str | None, obj: Object | None,
                entries: list[tuple[int, dict]], answers: list[str], rc: ReflectionConfig, info: dict) -> dict:
    frames = ep.frames
    hit = "an unknown object" if obj is None else f"a {obj.category.replace('_', ' ')} (track {tid})"
    short = len(entries) < rc.m
    note = (f"only {len(entries)} of {rc.m} frames: the episode starts "
            f"{(frames[crash].timestamp_us - frames[0].timestamp_us) / 1e6:.1f} s before the accident") if short else ""
    lines = [f"The ego vehicle collided with {hit} at frame {frames[crash].index}. "
             f"The last {len(entries)} decisions before the accident ({rc.hz:g} Hz)" + (f" ({note})" if note else "")
             + ":"]
    for _, e in entries:
        lines.append(f"### t-{e['seconds_before']:.0f}s\nScene: {e['description']}\nEgo state: {e['ego_text']}\n"
                     f"## Reasoning\n{e['reasoning']}\n## Decision\n{e['decision']}")
    lines.append("Which decisions led to the accident? Give the corrected reasoning and decision for each.")
    if answers:
        reference = "\n\n".join(answers)
    elif info["mode"] == "replay" and info.get("error"):
        reference = f"No correction could be verified: {info['error']}."
    elif info["mode"] == "replay" and info["avoidable"]:
        ea = info["earliest_avoiding"]
        reference = (f"Replayed with {ea['decision']} {ea['seconds_before']:.0f} s before the accident ({_after(rc)}), "
                     "the ego would not have collided, but the scene description does not state the collision "
                     "object there, nor at a later queued decision that avoids it: no correction can cite it.")
    elif info["mode"] == "replay":
        reference = ("No queued decision could have avoided the accident: each replayed with "
                     f"{', '.join(rc.replay_candidates)} instead (a lane change only into a lane stated free; "
                     f"{_after(rc)}) still ends in the collision.")
    elif info["avoidable"]:
        reference = "No decision needs correcting."
    else:
        reference = ("No queued decision could have avoided the accident: the collision object was not in view, or "
                     f"neither a free lane nor braking within {rc.max_brake_mps2:.0f} m/s² would have avoided it.")
    return {"kind": "prompt", "id": f"{dataset}/{ep.episode_id}/accident@{frames[crash].index}",
            "dataset": dataset, "episode_id": ep.episode_id, "split": split,
            "accident_frame_index": frames[crash].index, "collision_track_id": tid,
            "queue": [e for _, e in entries], "queue_complete": not short, "queue_note": note,
            "messages": [{"role": "system", "content": REFLECTION_SYSTEM_PROMPT},
                         {"role": "user", "content": "\n\n".join(lines)}],
            "reference": reference, "verification": info}


def write_reflection(rows: list[dict], out_dir: str | os.PathLike) -> dict:
    """Write the prompt rows to ``out_dir/prompts.jsonl`` (atomically); returns counts."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prompts = [r for r in rows if r.get("kind", "prompt") == "prompt"]
    write_jsonl_atomic(out / "prompts.jsonl", ({k: v for k, v in r.items() if k != "kind"} for r in prompts))
    return {"prompts": len(prompts), "queued_frames": sum(len(r["queue"]) for r in prompts),
            "verification": verification_counts(prompts)}


def verification_counts(prompts: list[dict]) -> dict:
    """What the replay proved over the prompt rows: written corrections ``verified`` (``unverified_written``:
    ``verify=physics`` only), physics proposals ``unverified_dropped``; accidents ``avoidable`` (some queued
    decision replayed otherwise avoids it), ``corrected`` (a verified correction is written),
    ``corrected_at_earliest`` (from the earliest avoiding queued frame), ``unavoidable`` (every queued decision
    replayed, none avoids it) and ``not_verifiable`` (no replay, or one that does not reproduce the log)."""
    info = [p.get("verification") or {} for p in prompts]
    replayed = [i for i in info if i.get("mode") == "replay"]
    return {"accidents": len(prompts), "verified": sum(i.get("verified", 0) for i in info),
            "unverified_written": sum(i.get("unverified_written", 0) for i in info),
            "unverified_dropped": sum(i.get("unverified_dropped", 0) for i in info),
            "avoidable": sum(bool(i.get("avoidable")) for i in info),
            "corrected": sum(bool(i.get("corrected")) for i in info),
            "corrected_at_earliest": sum(bool(i.get("corrected_at_earliest")) for i in replayed),
            "unavoidable": sum(not i.get("avoidable") and not i.get("error") for i in replayed),
            "not_verifiable": sum(bool(i.get("error")) for i in replayed)}
