"""Reflection examples: from a log with an accident, the slow system's reflection prompt and corrected memories.

For the first crashed frame of an episode (``Frame.crashed``) at time t_c:

1. **Queue**: the last ``m`` (10) frames before it at ``hz`` (1 Hz): for k = m .. 1 the latest frame at or before
   t_c - k/hz (frames before the log starts are left out), each with its D / R / S. D/R/S are the agent's own
   when the frame carries them (``extras[description_key]``, ``extras["reasoning"]``, ``extras["decision"]``, as
   the closed-loop runner logs them), else those of the memory bank built from the same frame.
2. **Prompt** (a) for the slow system: a ``messages`` list (system + user) that lists the queue, names the
   collision and asks which decisions were wrong and what the corrected reasoning and decision are, plus a
   ``reference`` answer from the analytic correction below.
3. **Corrected memories** (b) R_n / S_n, analytic: the collision object is ``extras["collision_track_id"]`` of the
   crash frame, else the nearest object there. For each queued frame (ego frame: x forward, y left; v the ego
   speed in m/s; stopping need = v²/(2·``comfort_decel_mps2``) + ``margin_m``), see :func:`safe_action`:

   * a lane change (original LCL/LCR) towards the object's side (|y| > ``lane_half_width_m``) -> ``IDLE``
     (abort the change);
   * object ahead in the ego lane: ``STOP`` when the gap to its rear <= the stopping need or
     <= ``stop_distance_m``, otherwise ``DC``;
   * object ahead off the ego lane (it later entered the path): the same test on the box-to-box clearance
     (rule ``yield_crossing`` for vehicles);
   * object beside (overlapping the ego's length) -> ``DC``;
   * object behind: ``IDLE`` when the original was DC/STOP and the follower was within its
     ``follower_headway_s`` time gap (do not brake into a follower); otherwise the original stands;
   * object not in the frame (or unknown): ``DC`` when moving, else ``STOP``.

   An original decision at least as cautious as the safe one (STOP > DC > IDLE/LCL/LCR > AC) is kept: a STOP
   is never "corrected" to DC. A corrected memory is written only where the safe action differs from the
   original S. Its reasoning R_n is about the scene (present tense, no mention of the later collision, since
   it trains and prompts the fast system); the look-back sentence is in ``extras["reflection_note"]`` and in
   the prompt's ``reference``. It is an ``Experience`` with ``origin="reflection"``, ``outcome="ok"``, id
   ``<original id>#reflection`` and ``extras`` naming the original decision, the accident frame and the
   seconds before it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from workbench.builders.labels import label_episode
from workbench.builders.memory.config import MemoryConfig, ReflectionConfig
from workbench.builders.memory.experiences import experience_id, frame_request, make_experience
from workbench.builders.memory.teachers import Teacher
from workbench.fileio import write_jsonl_atomic
from workbench.logs.schema import Episode, Frame, Object, ego_state_vector
from workbench.runtime.memory import Experience, SourceRef
from workbench.runtime.prompts import rules_text
from workbench.runtime.vocabulary import ACTION_WORDS, META_ACTIONS, TRAFFIC_RULES, VRUS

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


def _clearance(o: Object) -> float:
    """Box-to-box clearance (m) between ``o`` and an ego box of 4.8 x 2.0 m at the origin."""
    if o.box is None:
        return o.distance if o.distance is not None else math.inf
    dx = max(abs(o.box.center[0]) - o.box.size[0] / 2 - 2.4, 0.0)
    dy = max(abs(o.box.center[1]) - o.box.size[1] / 2 - 1.0, 0.0)
    return math.hypot(dx, dy)


def collision_object(frame: Frame) -> Object | None:
    """The object hit in the crash frame: ``extras["collision_track_id"]``, else the nearest object marked
    ``vehicle.crashed`` (the simulator marks the other party so), else the object with the least clearance."""
    tid = frame.extras.get("collision_track_id")
    if tid is not None:
        for o in frame.objects:
            if o.track_id == str(tid):
                return o
    located = [o for o in frame.objects if o.box is not None or o.distance is not None]
    marked = [o for o in located if "vehicle.crashed" in o.attributes]
    pool = marked or located
    return min(pool, key=_clearance) if pool else None


#: How cautious a meta-action is for a hazard in the path (an original at least this cautious is kept).
_CAUTION = {"AC": 0, "IDLE": 1, "LCL": 1, "LCR": 1, "DC": 2, "STOP": 3}
_EGO_HALF_LENGTH_M = 2.4


def safe_action(frame: Frame, obj: Object | None, original: str | None, cfg: ReflectionConfig) -> tuple[str, str, str]:
    """``(decision, rule, why)``: the action that would have avoided the collision (module docstring).

    Returns ``original`` itself (with an empty ``why``) when the original was already the safe choice.
    """
    v = max(frame.ego.speed, 0.0)
    if obj is None or obj.box is None:
        new, rule, why = ("DC" if v > 0.5 else "STOP"), "safe_gap", "A collision risk ahead is not yet visible, so I keep a margin"
        return _keep_cautious(original, new, rule, why)
    x, y = obj.box.center[0], obj.box.center[1]
    half_len = obj.box.size[0] / 2
    noun = obj.category.replace("_", " ")
    rule = "yield_pedestrian" if obj.category in VRUS else "safe_gap"
    off_lane = abs(y) > cfg.lane_half_width_m
    if original in ("LCL", "LCR") and off_lane and (y > 0) == (original == "LCL"):
        side = "left" if y > 0 else "right"
        return "IDLE", "safe_lane_change", f"The {noun} {abs(x):.0f} m {'ahead' if x > 0 else 'beside me'} on the " \
                                           f"{side} occupies the target lane"
    need = v * v / (2 * cfg.comfort_decel_mps2) + cfg.margin_m
    if x - half_len > _EGO_HALF_LENGTH_M:  # ahead
        if off_lane:
            gap = _clearance(obj)
            where = f"{gap:.0f} m ahead on the {'left' if y > 0 else 'right'}, in the path I am about to take"
            if rule == "safe_gap":  # a vehicle off my lane that I later hit entered my path
                rule = "yield_crossing"
        else:
            gap = max(x - half_len, 0.0)
            where = f"{gap:.0f} m ahead in my lane"
        if gap <= need:
            return _keep_cautious(original, "STOP", rule,
                                  f"The {noun} is {where}, within my stopping distance of {need:.0f} m")
        if gap <= cfg.stop_distance_m:
            return _keep_cautious(original, "STOP", rule,
                                  f"The {noun} is {where}, closer than {cfg.stop_distance_m:.0f} m")
        return _keep_cautious(original, "DC", rule, f"The {noun} is {where} and I am closing in")
    if x + half_len < -_EGO_HALF_LENGTH_M:  # behind
        gap = max(-(x + half_len) - _EGO_HALF_LENGTH_M, 0.0)
        follower_speed = math.hypot(*obj.velocity)
        if original in ("DC", "STOP") and gap <= follower_speed * cfg.follower_headway_s + cfg.margin_m:
            return "IDLE", "keep_lane", f"The {noun} {gap:.0f} m behind me cannot stop if I brake"
        return original or "IDLE", "keep_lane", ""
    return _keep_cautious(original, "DC", rule, f"The {noun} beside me is too close to my path")


def _keep_cautious(original: str | None, new: str, rule: str, why: str) -> tuple[str, str, str]:
    if original is not None and _CAUTION.get(original, -1) >= _CAUTION[new]:
        return original, rule, ""
    return new, rule, why


def _queue_entry(frame: Frame, row: dict | None, cfg: MemoryConfig) -> dict:
    rc = cfg.reflection
    d = frame.extras.get(cfg.description_key)
    r = frame.extras.get(rc.reasoning_key)
    s = frame.extras.get(rc.decision_key)
    if isinstance(s, str) and s in META_ACTIONS:
        return {"id": row["id"] if row else None, "description": d if isinstance(d, str) else (row or {}).get("description", ""),
                "ego_text": (row or {}).get("ego_text", ""), "reasoning": r if isinstance(r, str) else "",
                "decision": s, "agent": True}
    if row is None:
        return {}
    return {"id": row["id"], "description": row["description"], "ego_text": row["ego_text"],
            "reasoning": row["reasoning"], "decision": row["decision"], "agent": False}


def _queue(ep: Episode, dataset: str, split: str, cfg: MemoryConfig, rows_by_index: dict[int, dict],
           teacher: Teacher, crash: int) -> list[tuple[Frame, dict]]:
    """(frame, entry) of each queued frame before ``frames[crash]``; frames the bank skipped (``stride``) are
    described here with ``teacher``."""
    rc = cfg.reflection
    frames = ep.frames
    experts = None
    entries = []
    for j in accident_queue(frames, crash, rc.m, rc.hz):
        f = frames[j]
        row = rows_by_index.get(f.index)
        if row is None and f.extras.get(rc.decision_key) not in META_ACTIONS:
            experts = experts or label_episode(frames, cfg.labels)
            req, origin = frame_request(f, experience_id(dataset, ep.episode_id, f.index), cfg, experts[j])
            row = make_experience(req, teacher.teach([req])[0], f, source=ep.source, split=split,
                                  teacher_name=teacher.name, description_origin=origin).to_dict()
        e = _queue_entry(f, row, cfg)
        if not e:
            continue
        e.update(frame_index=f.index, seconds_before=round((frames[crash].timestamp_us - f.timestamp_us) / 1e6, 3))
        if e.get("id") is None:
            e["id"] = experience_id(dataset, ep.episode_id, f.index)
        e["ego_text"] = e["ego_text"] or (row or {}).get("ego_text", "")
        entries.append((f, e))
    return entries


def _corrections(ep: Episode, split: str, entries: list[tuple[Frame, dict]], tid: str | None, crash_frame: Frame,
                 rc: ReflectionConfig) -> tuple[list[dict], list[str]]:
    """The ``corrected`` experience rows and the reference answers, for queued decisions that were unsafe."""
    out: list[dict] = []
    answers = []
    for f, e in entries:
        fo = next((o for o in f.objects if o.track_id == tid), None) if tid is not None else None
        new, rule, why = safe_action(f, fo, e["decision"], rc)
        if new == e["decision"]:
            continue
        orig = e["decision"]
        # R_n reads as a reasoning about the scene itself (the fast system cannot know the future); the
        # look-back ("I chose X, which led to the accident") is the slow system's, kept in the reference answer.
        reasoning = (f"{why}. My speed is {f.ego.speed:.1f} m/s. Rule: {TRAFFIC_RULES[rule]} "
                     f"Therefore I should {ACTION_WORDS[new]} ({new}).")
        note = (f"{e['seconds_before']:.0f} s before a collision, I chose {orig} ({ACTION_WORDS.get(orig, orig)}), "
                "which led to the accident.")
        answers.append(f"### t-{e['seconds_before']:.0f}s\n## Reasoning\nReflection: {note} {reasoning}\n"
                       f"## Decision\n{new}")
        exp = Experience(
            id=f"{e['id']}#reflection",
            source_ref=SourceRef(ep.source, ep.episode_id, f.index, f.timestamp_us),
            description=e["description"], ego_text=e["ego_text"], reasoning=reasoning, decision=new, outcome="ok",
            origin="reflection", split=split, ego_state=[float(v) for v in ego_state_vector(f)],
            teacher={"name": "analytic", "rule": rule},
            extras={"reflection_of": e["id"], "original_decision": orig, "reflection_note": note,
                    "seconds_before_accident": e["seconds_before"],
                    "accident_frame_index": crash_frame.index, "collision_track_id": tid})
        exp.validate()
        out.append({"kind": "corrected", **exp.to_dict()})
    return out, answers


def reflect_episode(ep: Episode, dataset: str, split: str, cfg: MemoryConfig, rows_by_index: dict[int, dict],
                    teacher: Teacher) -> list[dict]:
    """Reflection rows of an episode with an accident: one ``prompt`` row and ``corrected`` experience rows.

    ``rows_by_index`` maps frame index -> the bank row (``Experience.to_dict()``) made from it; queued frames the
    bank skipped (``stride``) are described here with ``teacher``.
    """
    rc = cfg.reflection
    frames = ep.frames
    crash = next((i for i, f in enumerate(frames) if f.crashed), None)
    if crash is None:
        return []
    obj = collision_object(frames[crash])
    tid = None if obj is None else obj.track_id
    entries = _queue(ep, dataset, split, cfg, rows_by_index, teacher, crash)
    out, answers = _corrections(ep, split, entries, tid, frames[crash], rc)
    hit = "an unknown object" if obj is None else f"a {obj.category.replace('_', ' ')} (track {tid})"
    lines = [f"The ego vehicle collided with {hit} at frame {frames[crash].index}. "
             f"The last {len(entries)} decisions before the accident ({rc.hz:g} Hz):"]
    for _, e in entries:
        lines.append(f"### t-{e['seconds_before']:.0f}s\nScene: {e['description']}\nEgo state: {e['ego_text']}\n"
                     f"## Reasoning\n{e['reasoning']}\n## Decision\n{e['decision']}")
    lines.append("Which decisions led to the accident? Give the corrected reasoning and decision for each.")
    prompt = {"kind": "prompt", "id": f"{dataset}/{ep.episode_id}/accident@{frames[crash].index}",
              "dataset": dataset, "episode_id": ep.episode_id, "split": split,
              "accident_frame_index": frames[crash].index, "collision_track_id": tid,
              "queue": [e for _, e in entries],
              "messages": [{"role": "system", "content": REFLECTION_SYSTEM_PROMPT},
                           {"role": "user", "content": "\n\n".join(lines)}],
              "reference": "\n\n".join(answers) or "No decision needs correcting."}
    return [prompt, *out]


def write_reflection(rows: list[dict], out_dir: str | os.PathLike) -> dict:
    """Write the prompt rows to ``out_dir/prompts.jsonl`` (atomically); returns counts."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prompts = [r for r in rows if r.get("kind", "prompt") == "prompt"]
    write_jsonl_atomic(out / "prompts.jsonl", ({k: v for k, v in r.items() if k != "kind"} for r in prompts))
    return {"prompts": len(prompts), "queued_frames": sum(len(r["queue"]) for r in prompts)}
