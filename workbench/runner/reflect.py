"""Reflection in the loop: on an accident, the slow system reads the queue of the last m frames (1 Hz, each with
its D / R / S) and writes corrected experiences, which are embedded with the bundle's encoder and appended
durably to the bundle's bank, so the next decision can retrieve them.

The slow system is the analytic one of the memory builder, or (``reflection=llm``) an OpenAI-compatible endpoint
asked with that builder's reflection prompt (:mod:`workbench.runner.slow`), falling back to the analytic one
when its answer is unusable (or, ``on_failure=skip``, writing nothing). The analytic one is
``builders.memory.reflection.reflect_episode``, reused as is: the queue at ``hz``, the collision object, the
physics-checked avoiding action, R_n citing only what D states; it also renders the endpoint's prompt.
The frames handed to it carry the agent's own D / R / S in ``extras`` (``description``, ``reasoning``,
``decision``) — exactly the contract that builder reads from closed-loop logs.

Every correction, analytic or the endpoint's, is proven by a counterfactual replay of the episode
(:mod:`workbench.sim.replay`) on the live environment (``env``: its settings and controller, the episode seed
and every decision of the episode, which :class:`FrameQueue` keeps): one whose replay does not avoid the
accident is counted (``unverified_dropped``) and not appended. Without ``env`` no replay is possible; the
analytic corrections are then checked against the logged future only (``reflection.verify=physics``) and the
endpoint's taken as answered, and both are counted as ``unverified_written``.
"""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np

from workbench.agent.memory import Experience
from workbench.agent.reflection import collision_object, reflect_episode, verification_counts
from workbench.agent.teachers import get_teacher
from workbench.logs.schema import Episode, ego_state_vector
from workbench.runner.slow import corrected_experience
from workbench.sim.replay import ReplaySource, Verifier

DATASET = "drive"  # the first part of every appended experience's id


class FrameQueue:
    """The last ``m / hz`` seconds of frames (+ their images) at the policy rate: what reflection reads."""

    def __init__(self, m: int, hz: float, policy_hz: float):
        self.frames: deque = deque(maxlen=int(round(m / hz * policy_hz)) + 2)
        self.decisions: dict[int, str] = {}  # frame index -> decision, the whole episode: what a replay applies
        self.start_us: int | None = None  # the episode's first frame time: the 1 Hz queue's clock starts there

    def push(self, frame, image: np.ndarray, decision: str, reasoning: str | None, description: str) -> None:
        frame.extras.update(description=description, decision=decision,
                            reasoning=reasoning or f"No reasoning: the policy chose {decision}.")
        if self.start_us is None:
            self.start_us = int(frame.timestamp_us)
        self.frames.append((frame, image))
        self.decisions.setdefault(frame.index, decision)  # the crash frame is pushed once more, after the step

    def clear(self) -> None:
        self.frames.clear()
        self.decisions.clear()
        self.start_us = None


def make_verifier(env, queue: FrameQueue, seed: int, reflection_config) -> Verifier:
    """The replay of the episode that ended at the end of ``queue`` on ``env`` (reset by every replay: call
    between episodes), with the settings of ``reflection_config`` (``replay_then``, ``_hold_s``, ``_margin_s``)."""
    frames = [f for f, _ in queue.frames]
    crash = frames[-1].index
    src = ReplaySource(sim=env.config, seed=int(seed), episode_id=frames[-1].episode_id,
                       decisions={i: d for i, d in queue.decisions.items() if i < crash}, crash_index=crash,
                       poses={f.index: (float(f.ego.position[0]), float(f.ego.position[1])) for f in frames})
    hit = collision_object(frames[-1])
    rc = reflection_config
    return Verifier(src, then=rc.replay_then, hold_s=rc.replay_hold_s, margin_s=rc.replay_margin_s,
                    watch=None if hit is None else hit.track_id, env=env)


def reflect(bundle, queue: FrameQueue, episode_id: str, scenario: str, memory_config, m: int, hz: float,
            written_by: dict, slow=None, env=None) -> dict:
    """Reflect on the accident at the end of ``queue``; returns counts and the appended ids.

    ``slow``: a :class:`~workbench.runner.slow.SlowLLM` (``reflection=llm``) answers the builder's reflection
    prompt; its failure (counted in ``llm_failure``) falls back to the analytic corrections or to none
    (``on_failure``). None: the analytic slow system. ``env``: the episode's
    :class:`~workbench.sim.env.ClosedLoopEnv`, for the replay that proves each correction (module docstring);
    ``written_by["seed"]`` is the episode seed."""
    frames = [f for f, _ in queue.frames]
    images = {f.index: im for f, im in queue.frames}
    if not frames or not frames[-1].crashed:
        return {"accident": False, "corrected": 0, "appended": 0, "ids": []}
    rc = dataclasses.replace(memory_config.reflection, enabled=True, m=m, hz=hz)
    verifier = make_verifier(env, queue, written_by["seed"], rc) if env is not None and rc.verify == "replay" \
        else None
    if verifier is None:
        rc = dataclasses.replace(rc, verify="physics")
    cfg = dataclasses.replace(memory_config, reflection=rc)
    ep = Episode(episode_id=episode_id, source="highway", map_name=scenario, frame_rate_hz=2.0, frames=frames,
                 extras={"start_timestamp_us": queue.start_us})
    rows = reflect_episode(ep, DATASET, "train", cfg, {}, get_teacher("analytic", cfg.analytic), verifier)
    prompt = next((r for r in rows if r.get("kind", "prompt") == "prompt"), {})
    corrected = [Experience.from_dict({k: v for k, v in r.items() if k != "kind"}) for r in rows
                 if r.get("kind") == "corrected"]
    counts = verification_counts([prompt]) if prompt else {}
    info: dict = {"slow": "analytic", "verification": counts}
    if slow is not None and prompt:
        corrected, info = _ask_slow(slow, prompt, frames, corrected, episode_id, 1.0 / hz)
        info["verification"] = counts
        if info["llm_failure"] is None:  # the endpoint's own corrections: proven here like the analytic ones
            corrected = _verify_llm(corrected, verifier, counts, info)
    if verifier is not None:
        info["replays"] = verifier.replays
    appended = []
    if corrected:
        # Each memory's token is the one the live query of its frame had: a temporal encoder sees the frame
        # before it too (the queue holds every frame; an episode's first frame is its own previous one).
        by_index = {f.index: f for f in frames}
        at = [e.source_ref.frame_index for e in corrected]
        before = [j - 1 if j - 1 in by_index else j for j in at]
        tokens = bundle.embedder.embed_many(
            [[images[j]] for j in at], np.stack([ego_state_vector(by_index[j]) for j in at]),
            prev_views=[[images[j]] for j in before], prev_ego=np.stack([ego_state_vector(by_index[j]) for j in before]))
        for e, tok in zip(corrected, tokens, strict=True):
            # A restarted episode finds what its killed attempt appended already: still this episode's.
            if bundle.append(e, tok, written_by) or _written_by(bundle, e.id) == written_by:
                appended.append(e.id)
    return {"accident": True, "corrected": len(corrected), "appended": len(appended), "ids": appended,
            "queue": len(prompt.get("queue", [])), "reference": prompt.get("reference", "")[:400], **info}


def _ask_slow(slow, prompt: dict, frames: list, analytic: list[Experience], episode_id: str,
              period_s: float) -> tuple[list[Experience], dict]:
    """(the experiences to append, what the endpoint did): its corrections, else the fallback's."""
    ans = slow.reflect(prompt["messages"], prompt["queue"], period_s)
    info = {"slow": "llm", "llm_failure": ans.failure, "llm_detail": ans.detail, "llm_corrections": len(ans.corrections),
            "llm_rejected": len(ans.rejected), "llm_unchanged": ans.unchanged,
            "llm_raw": (ans.raw or "")[:400] or None}
    if ans.failure is not None:
        fallback = slow.cfg.on_failure
        info["slow"] = f"{fallback} (llm {ans.failure})" if fallback == "analytic" else f"none (llm {ans.failure})"
        return (analytic if fallback == "analytic" else []), info
    by_index = {f.index: f for f in frames}
    crash = frames[-1].index
    return [corrected_experience(e, dec, why, by_index[e["frame_index"]], "highway", episode_id, crash,
                                 slow.cfg.model) for e, dec, why in ans.corrections], info


def _verify_llm(corrected: list[Experience], verifier: Verifier | None, counts: dict, info: dict) -> list[Experience]:
    """The endpoint's corrections the replay proves (each: its decision avoids the accident where the logged one,
    held the same way, does not), with the replay's evidence; the others counted in ``llm_unverified``."""
    if verifier is None:
        counts["unverified_written"] = len(corrected)
        return corrected
    kept = []
    for e in corrected:
        j = e.source_ref.frame_index
        control, out = verifier(j, None), verifier(j, e.decision)
        if control.get("error") or out.get("error") or not control["collided"] or out["collided"]:
            continue
        e.extras.update(verified=True, replay={
            "frame_index": j, "decision": e.decision, "collided": False, "min_gap_m": out.get("min_gap_m"),
            "frames": out.get("frames"), "end": out.get("end"), "then": verifier.then, "hold_s": verifier.hold_s,
            "control": {k: control.get(k) for k in ("collided", "min_gap_m", "frames", "end", "crash_index")}
            | {"decision": e.extras["original_decision"]}})
        kept.append(e)
    info["llm_unverified"] = len(corrected) - len(kept)
    counts["verified"], counts["unverified_dropped"] = len(kept), counts["unverified_dropped"] + len(corrected) - len(kept)
    return kept


def _written_by(bundle, exp_id: str) -> dict | None:
    """Who appended ``exp_id`` to the bundle's memory log (its record's ``written_by``), or None."""
    return next((r.get("written_by") for r in bundle.log.records if r.get("id") == exp_id), None)

