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
"""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np

from workbench.agent.memory import Experience
from workbench.agent.reflection import reflect_episode
from workbench.agent.teachers import get_teacher
from workbench.logs.schema import Episode, ego_state_vector
from workbench.runner.slow import corrected_experience

DATASET = "drive"  # the first part of every appended experience's id


class FrameQueue:
    """The last ``m / hz`` seconds of frames (+ their images) at the policy rate: what reflection reads."""

    def __init__(self, m: int, hz: float, policy_hz: float):
        self.frames: deque = deque(maxlen=int(round(m / hz * policy_hz)) + 2)

    def push(self, frame, image: np.ndarray, decision: str, reasoning: str | None, description: str) -> None:
        frame.extras.update(description=description, decision=decision,
                            reasoning=reasoning or f"No reasoning: the policy chose {decision}.")
        self.frames.append((frame, image))

    def clear(self) -> None:
        self.frames.clear()


def reflect(bundle, queue: FrameQueue, episode_id: str, scenario: str, memory_config, m: int, hz: float,
            written_by: dict, slow=None) -> dict:
    """Reflect on the accident at the end of ``queue``; returns counts and the appended ids.

    ``slow``: a :class:`~workbench.runner.slow.SlowLLM` (``reflection=llm``) answers the builder's reflection
    prompt; its failure (counted in ``llm_failure``) falls back to the analytic corrections or to none
    (``on_failure``). None: the analytic slow system."""
    frames = [f for f, _ in queue.frames]
    images = {f.index: im for f, im in queue.frames}
    if not frames or not frames[-1].crashed:
        return {"accident": False, "corrected": 0, "appended": 0, "ids": []}
    cfg = dataclasses.replace(memory_config, reflection=dataclasses.replace(memory_config.reflection, enabled=True,
                                                                             m=m, hz=hz))
    ep = Episode(episode_id=episode_id, source="highway", map_name=scenario, frame_rate_hz=2.0, frames=frames)
    rows = reflect_episode(ep, DATASET, "train", cfg, {}, get_teacher("analytic", cfg.analytic))
    prompt = next((r for r in rows if r.get("kind", "prompt") == "prompt"), {})
    corrected = [Experience.from_dict({k: v for k, v in r.items() if k != "kind"}) for r in rows
                 if r.get("kind") == "corrected"]
    info: dict = {"slow": "analytic"}
    if slow is not None and prompt:
        corrected, info = _ask_slow(slow, prompt, frames, corrected, episode_id, 1.0 / hz)
    appended = []
    if corrected:
        views = [[images[e.source_ref.frame_index]] for e in corrected]
        ego = np.stack([ego_state_vector(next(f for f in frames if f.index == e.source_ref.frame_index))
                        for e in corrected])
        tokens = bundle.embedder.embed_many(views, ego)
        for e, tok in zip(corrected, tokens, strict=True):
            if bundle.append(e, tok, written_by):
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
