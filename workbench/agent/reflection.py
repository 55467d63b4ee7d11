"""Reflection examples: from a log with an accident, the slow system's reflection prompt and corrected memories.

For the first crashed frame of an episode (``Frame.crashed``) at time t_c:

1. **Queue**: the last ``m`` (10) frames before it at ``hz`` (1 Hz), as a queue filled on a clock started with the
   episode holds them (:func:`accident_queue`; ``Episode.extras["start_timestamp_us"]`` when the frames given
   begin later than the episode), each with its D / R / S. D/R/S are the agent's own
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

   With ``verify=physics`` corrections are written from the **earliest** queued frame at which an avoiding
   action exists on (the first carries ``extras["earliest_avoidable"]``), for each frame whose original decision
   differs; with the replay (point 4) the correction at the earliest avoiding frame carries it. Frames where no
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
   first, then ``replay_candidates``). Every queued frame is replayed, oldest first.

   A queued frame is an **avoiding frame** when a decision there avoids the accident *robustly* at a frame that
   *shows its cause*:

   * **robust**: the replay keeps at least ``ROBUST_MIN_GAP_M`` (1 m) of box clearance to the collision object,
     and so does the same decision held ``ROBUST_LONGER_HOLD_S`` (0.5 s) longer before the policy takes over,
     and held to the end with no policy after it
     (:func:`~workbench.agent.reflection_actions.robustness`). A different action seconds early can shift the
     traffic's timing so that it happens to miss the ego, or leave the policy after it a lucky opening; such a
     miss does not survive the longer hold or the hold to the end, and is counted (``fragile_frames``), not
     used.
   * **shows its cause**: the collision object is in the frame's facts, logged with a box within the facts'
     range, whether or not D names it (:func:`~workbench.agent.reflection_actions.observable`). A robust
     avoidance at a frame that does not show the object (``unobserved_avoiding``: it is beyond the logged
     range, or not yet on the road) is reported, but the accident is not avoidable from what the fast system
     saw.

   The **earliest avoiding frame** is the oldest such frame; an accident with one is ``avoidable``. A correction
   is written at every avoiding frame whose D states the collision object (a correction cites what it avoids);
   an avoiding frame whose D does not is a facts gap, and the reference says no correction can cite it. The
   accident is ``corrected_at_earliest`` when its first correction is at the earliest avoiding frame. The record
   carries the evidence (``extras["replay"]``, with the robustness replays), the prompt row a ``verification``
   summary (:func:`verification_counts` adds them up and, per accident, gives each line of
   :func:`~workbench.agent.reflection_records.accident_summary`); an accident is called unavoidable only when no
   replayed decision avoids it robustly. ``verify=physics`` keeps the physics alone, for logs no simulator can
   replay (records marked ``verified: False``).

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
from workbench.agent.labels import label_episode
from workbench.agent.memory_config import MemoryConfig, ReflectionConfig
from workbench.agent.prompts import rules_text
from workbench.agent.reflection_actions import _CAUTION as _CAUTION
from workbench.agent.reflection_actions import _EGO_HALF_LENGTH_M as _EGO_HALF_LENGTH_M
from workbench.agent.reflection_actions import ROBUST_MIN_GAP_M, robust_variants, variant_words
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
from workbench.agent.reflection_actions import observable as observable
from workbench.agent.reflection_actions import replay_search as replay_search
from workbench.agent.reflection_actions import required_decel as required_decel
from workbench.agent.reflection_actions import safe_action as safe_action
from workbench.agent.reflection_records import after_words, correction_row, physics_how, seconds_text
from workbench.agent.reflection_records import verification_counts as verification_counts
from workbench.agent.teachers import Teacher
from workbench.agent.vocabulary import ACTION_WORDS, META_ACTIONS
from workbench.fileio import write_jsonl_atomic
from workbench.logs.schema import Episode, Frame, Object

REFLECTION_SYSTEM_PROMPT = (
    "You are the slow system (the reflective, heuristic process) of an autonomous driving agent. The fast system "
    "made the decisions below, one per second, and the car then had an accident. Find the decisions that led to "
    "the accident and correct them. Traffic rules:\n" + rules_text() +
    f"\nActions: {', '.join(META_ACTIONS)}.\nFor every wrong decision answer:\n### t-<seconds>s\n"
    "## Reasoning\n<corrected reasoning>\n## Decision\n<ACTION>")


def accident_queue(frames: list[Frame], crash_index: int, m: int = 10, hz: float = 1.0,
                   start_us: int | None = None) -> list[int]:
    """Positions in ``frames`` of the queue before ``frames[crash_index]`` (oldest first, no repeats).

    The queue is what a queue filled at ``hz`` since the episode's start holds when the accident happens: its
    clock ticks at ``start_us`` (default: the first frame's time) + k / ``hz``, and for each of the last ``m``
    ticks before the crash it holds the latest frame at or before the tick. A clock counted back from the crash
    would know the crash in advance; at the start of an episode it would also skip the first frame, the only
    decision an early accident may hinge on. Ticks before the first frame are left out."""
    t_c = frames[crash_index].timestamp_us
    t0 = frames[0].timestamp_us if start_us is None else int(start_us)
    period_us = int(round(1e6 / hz))
    ticks = max(0, -(-(t_c - t0) // period_us))  # the ticks t0 + k * period strictly before t_c
    out: list[int] = []
    j = 0
    for k in range(max(0, ticks - m), ticks):
        target = t0 + k * period_us
        if target < frames[0].timestamp_us:
            continue
        while j + 1 < crash_index and frames[j + 1].timestamp_us <= target:
            j += 1
        if frames[j].timestamp_us <= target and (not out or out[-1] != j):
            out.append(j)
    return out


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
    for j in accident_queue(frames, crash, rc.m, rc.hz, ep.extras.get("start_timestamp_us")):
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
        row, answer = correction_row(ep, split, e, ep.frames[j], crash, tid, new, rule_id, physics_how(physics, rc),
                                      j == first_j, {"reflection_physics": physics, "verified": False})
        out.append(row)
        answers.append(answer)
    return out, answers, {"mode": "physics", "avoidable": first_j is not None, "corrected": bool(out), "verified": 0,
                          "unverified_written": len(out), "unverified_dropped": 0}


def _replay_corrections(ep: Episode, split: str, entries: list[tuple[int, dict]], crash: int, tid: str | None,
                        rc: ReflectionConfig, verify: Verify | None) -> tuple[list[dict], list[str], dict]:
    """Corrections the counterfactual replay proves (``verify=replay``; module docstring, point 4): at each
    queued frame that shows the collision object, whose D states it and whose logged decision (held, then
    ``replay_then``) still collides, the first candidate that avoids the accident robustly. The physics'
    proposals the replay does not confirm, or that cannot be replayed, are counted (``unverified_dropped``) and
    not written."""
    frames = ep.frames
    out, answers, evidence = [], [], []
    info = {"mode": "replay", "corrected": False, "verified": 0, "unverified_dropped": 0, "error": None,
            "corrected_frame_index": None, "earliest_avoiding": None, "unobserved_avoiding": None,
            "fragile_frames": [], "then": rc.replay_then, "hold_s": rc.replay_hold_s,
            "robust": {"min_gap_m": ROBUST_MIN_GAP_M, "variants": robust_variants(rc)}}
    for j, e in entries:
        proposal = avoiding_action(frames, j, crash, tid, e["decision"], rc)
        proposed = proposal is not None and proposal[0] != e["decision"]
        if verify is None or info["error"]:
            info["unverified_dropped"] += int(proposed)
            continue
        res = replay_search(frames, j, crash, tid, e["decision"], rc, verify)
        found = res["found"]
        evidence.append({k: v for k, v in res.items() if k != "found"} | {"found": found and found[0]})
        if res["error"]:
            info["error"] = res["error"]
            info["unverified_dropped"] += int(proposed)
            continue
        where = {"frame_index": frames[j].index, "seconds_before": e["seconds_before"]}
        if found is None and res["fragile"]:
            info["fragile_frames"].append(frames[j].index)
        elif found is not None and not res["observable"]:
            info["unobserved_avoiding"] = info["unobserved_avoiding"] or where | {"decision": found[0]}
        elif found is not None and info["earliest_avoiding"] is None:
            info["earliest_avoiding"] = where | {"decision": found[0], "stated": res["stated"],
                                                 "min_gap_m": found[2].get("min_gap_m")}
        if found is None or not res["observable"] or not res["stated"]:
            info["unverified_dropped"] += int(proposed)
            continue
        new, rule_id, outcome, rob = found
        first = frames[j].index == info["earliest_avoiding"]["frame_index"]
        if not info["corrected"]:
            info["corrected"], info["corrected_frame_index"] = True, frames[j].index
        replay = {"frame_index": frames[j].index, "decision": new, "collided": outcome["collided"],
                  "min_gap_m": outcome.get("min_gap_m"), "frames": outcome.get("frames"), "end": outcome.get("end"),
                  "then": rc.replay_then, "hold_s": rc.replay_hold_s,
                  "control": res["control"] | {"decision": e["decision"]},
                  "robust": {"min_gap_m": ROBUST_MIN_GAP_M, "variants": rob["variants"]}}
        gap = outcome.get("min_gap_m")
        also = " or ".join(variant_words(v) for v in robust_variants(rc))
        how = (f"replayed with {new} here ({after_words(rc)}), the ego does not collide"
               + (f" and keeps at least {gap:.1f} m from it" if gap is not None else "")
               + (f", {also} as well" if also else ""))
        extras = {"replay": replay, "verified": True}
        if proposal is not None and "required_decel_mps2" in proposal[2]:
            extras["reflection_physics"] = proposal[2]
        row, answer = correction_row(ep, split, e, frames[j], crash, tid, new, rule_id, how, first, extras)
        out.append(row)
        answers.append(answer)
        info["verified"] += 1
    info["avoidable"] = info["earliest_avoiding"] is not None
    info["corrected_at_earliest"] = info["corrected"] and \
        info["corrected_frame_index"] == info["earliest_avoiding"]["frame_index"]
    info["frames"] = evidence
    return out, answers, info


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
        lines.append(f"### t-{seconds_text(e['seconds_before'])}s\nScene: {e['description']}\nEgo state: {e['ego_text']}\n"
                     f"## Reasoning\n{e['reasoning']}\n## Decision\n{e['decision']}")
    lines.append("Which decisions led to the accident? Give the corrected reasoning and decision for each.")
    if answers:
        reference = "\n\n".join(answers)
    elif info["mode"] == "replay" and info.get("error"):
        reference = f"No correction could be verified: {info['error']}."
    elif info["mode"] == "replay" and info["avoidable"]:
        ea = info["earliest_avoiding"]
        reference = (f"Replayed with {ea['decision']} {seconds_text(ea['seconds_before'])} s before the accident "
                     f"({after_words(rc)}), the ego would not have collided, but the scene description does not "
                     "state the collision object there, nor at a later queued decision that avoids it: no "
                     "correction can cite it.")
    elif info["mode"] == "replay" and info.get("unobserved_avoiding"):
        ua = info["unobserved_avoiding"]
        reference = (f"Replayed with {ua['decision']} {seconds_text(ua['seconds_before'])} s before the accident "
                     f"({after_words(rc)}), the ego would not have collided, but that scene does not show the "
                     "collision object (it is not logged within the facts' range), and no queued decision that "
                     "shows it avoids the accident: no correction can be drawn from a scene without its cause.")
    elif info["mode"] == "replay":
        reference = ("No queued decision could have avoided the accident: each replayed with "
                     f"{', '.join(rc.replay_candidates)} instead (a lane change only into a lane stated free; "
                     f"{after_words(rc)}) still ends in the collision"
                     + (", or misses it only by the replay's exact timing or the policy after it (frames "
                        f"{', '.join(str(x) for x in info['fragile_frames'])})" if info["fragile_frames"] else "")
                     + ".")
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
            "verification": verification_counts(prompts, per_accident=True)}
