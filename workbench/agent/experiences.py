"""How one log frame becomes an experience: the teacher request (D, ego text, critical objects, expert
label) and the :class:`~workbench.agent.memory.Experience` made from the teacher's answer. Shared by the
bank builder and the reflection builder."""

from __future__ import annotations

import random
from typing import Any

from workbench.agent.facts import facts_from_frame
from workbench.agent.facts_text import describe_facts
from workbench.agent.facts_vector import facts_vector
from workbench.agent.memory import Experience, SourceRef
from workbench.agent.memory_config import MemoryConfig
from workbench.agent.prompts import ego_text
from workbench.agent.rules import predicate_vector
from workbench.agent.scene import critical_contexts
from workbench.agent.teachers import TeachRequest, TeachResult
from workbench.logs.schema import Episode, Frame, ego_state_vector


def experience_id(dataset: str, episode_id: str, frame_index: int) -> str:
    return f"{dataset}/{episode_id}/{frame_index}"


def frame_request(frame: Frame, exp_id: str, cfg: MemoryConfig, expert: str | None) -> tuple[TeachRequest, str]:
    """The teacher request of one frame and where its D came from (``vlm`` | ``template``). The expert label is
    binding (``expert_decision``) only with ``teacher_mode=explain_expert``."""
    facts = facts_from_frame(frame)
    vlm = frame.extras.get(cfg.description_key)
    if isinstance(vlm, str) and vlm.strip():
        description, origin = vlm.strip(), "vlm"
    else:
        rng = random.Random(f"{cfg.seed}:{frame.episode_id}:{frame.index}")
        description, origin = describe_facts(facts, rng), "template"
    ctxs = critical_contexts(frame, cfg.policy)
    limit = frame.extras.get("speed_limit_mps")
    req = TeachRequest(id=exp_id, description=description, ego_text=ego_text(frame), objects=[c.obj for c in ctxs],
                       expert_decision=expert if cfg.teacher_mode == "explain_expert" else None,
                       speed_mps=frame.ego.speed, command=frame.command,
                       speed_limit_mps=float(limit) if isinstance(limit, (int, float)) else None,
                       crashed=frame.crashed, facts=facts)
    return req, origin


def has_expert(ep: Episode, frame: Frame, mode: str) -> bool:
    """Whether the frame's expert label is used (``MemoryConfig.expert_labels``)."""
    if mode == "never":
        return False
    if mode == "always":
        return True
    return frame.meta_action is not None or frame.controls is not None or len(ep.frames) > 1


def make_experience(req: TeachRequest, res: TeachResult, frame: Frame | None, *, source: str, split: str,
                    teacher_name: str, outcome: str = "ok", description_origin: str = "template",
                    expert_action: str | None = None) -> Experience:
    """An :class:`Experience` from a request, its teacher answer and the frame it describes; ``expert_action``
    is the expert's own label (kept apart from S), defaulting to the binding ``req.expert_decision``."""
    meta: dict[str, Any] = {"name": teacher_name}
    # The LLM teacher's per-answer provenance (llm_decision, disagrees, cached, attempts, latency_s).
    meta.update(getattr(res, "meta", None) or {})
    if res.rule:
        meta["rule"] = res.rule
    if res.rule_id:
        meta["rule_id"] = res.rule_id
    if res.failed:
        meta.update(failed=True, raw=res.raw, error=res.error)
    extras: dict[str, Any] = {"decision_source": "expert" if req.expert_decision is not None else "teacher",
                              "description_source": description_origin}
    if frame is not None and frame.controls is not None:
        extras["steer"] = round(float(frame.controls.steer), 6)  # normalised [-1, 1]; LeapAD's D carries it
    if req.facts is not None:  # what the quality stats' facts classifier reads (agent.facts_vector.FACT_FEATURES)
        extras["facts_vector"] = [round(float(v), 3) for v in facts_vector(req.facts.to_dict())]
        extras["rule_predicates"] = predicate_vector(req.facts)  # agent.rules.PREDICATE_FEATURES
    ref = None if frame is None else SourceRef(source=source, episode_id=frame.episode_id, frame_index=frame.index,
                                               timestamp_us=frame.timestamp_us)
    return Experience(
        id=req.id, source_ref=ref, description=req.description, ego_text=req.ego_text,
        reasoning=res.reasoning, decision=None if res.failed else res.decision, outcome=outcome,
        origin=teacher_name if teacher_name in ("analytic", "llm", "import") else "analytic", split=split,
        ego_state=[] if frame is None else [float(v) for v in ego_state_vector(frame)], teacher=meta,
        extras=extras, expert_action=expert_action if expert_action is not None else req.expert_decision,
    )
