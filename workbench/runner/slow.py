"""The slow system behind an OpenAI-compatible endpoint (``reflection=llm``): it is sent the memory builder's own
reflection prompt (``builders.memory.reflection``: ``REFLECTION_SYSTEM_PROMPT`` + the queue of the last m
decisions before the accident, each with its D / R / S) through the builder's HTTP client (``LLMTeacher``),
and its answer is parsed into corrected experiences.

The answer format is the prompt's: for every wrong decision ``### t-<seconds>s`` then ``## Reasoning …
## Decision X``. Each block is matched to the queued decision that many seconds before the accident (the
nearest within half a queue period) and parsed with the shared parser (``agent.prompts.parse_answer``).
A block is **rejected** (and counted) when its time matches no queued decision, its answer does not parse or
its action is out of vocabulary; an answer without blocks that says no decision needs correcting (the
prompt's reference wording) writes nothing; a block whose decision equals the original one is no correction and is
dropped. The whole answer **fails** (``error``: no reply, a timeout or an HTTP error; ``unparseable``: no block
survives) and the caller falls back (``reflection_llm.on_failure``: the analytic reflection, or nothing).
The caller (:mod:`workbench.runner.reflect`) then replays the episode with each surviving correction and
appends only those whose replay avoids the accident, with that evidence in ``extras["replay"]``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

from workbench.agent.memory import Experience, SourceRef
from workbench.agent.prompts import parse_answer
from workbench.agent.teacher_llm import LLMTeacher, LLMTeacherConfig
from workbench.errors import ConfigError
from workbench.logs.schema import ego_state_vector

_NOTHING = re.compile(r"\bno (queued )?decision", re.IGNORECASE)  # the prompt's reference wording for "no correction"
_BLOCK = re.compile(r"^\s*#{1,4}\s*t\s*-\s*(?P<s>\d+(?:\.\d+)?)\s*s\b[^\n]*$", re.IGNORECASE | re.MULTILINE)


@dataclass
class SlowLLMConfig:
    """``reflection_llm.*``: the endpoint that reflects with ``reflection=llm`` (seconds)."""

    base_url: str = "http://127.0.0.1:8000/v1"  # the server's OpenAI-compatible root
    model: str = "slow-llm"
    api_key_env: str = ""  # NAME of the env var holding the key
    timeout_s: float = 60.0  # a reflection happens once per accident, off the decision path: it may take long
    max_retries: int = 1
    max_tokens: int = 1024
    on_failure: Literal["analytic", "skip"] = "analytic"  # analytic: write the analytic reflection instead

    def validate(self) -> None:
        if self.timeout_s <= 0 or self.max_tokens < 1 or self.max_retries < 0:
            raise ConfigError("reflection_llm: timeout_s must be > 0, max_tokens >= 1 and max_retries >= 0")


@dataclass
class SlowAnswer:
    corrections: list[tuple[dict, str, str]] = field(default_factory=list)  # (queue entry, decision, reasoning)
    rejected: list[str] = field(default_factory=list)  # why each rejected block was
    unchanged: int = 0  # blocks that repeat the original decision
    failure: str | None = None  # None | "error" | "unparseable"
    detail: str | None = None
    raw: str | None = None


def parse_reflection(text: str, queue: list[dict], period_s: float = 1.0) -> SlowAnswer:
    """The corrections of a reflection answer against the prompt's ``queue`` entries (module docstring)."""
    out = SlowAnswer(raw=text)
    heads = list(_BLOCK.finditer(text or ""))
    if not heads and _NOTHING.search(text or ""):
        return out  # "No decision needs correcting." / "No queued decision could have avoided …": nothing to write
    if not heads:
        out.failure, out.detail = "unparseable", "no '### t-<seconds>s' block"
        return out
    seen: set[int] = set()
    for i, m in enumerate(heads):
        body = text[m.end():heads[i + 1].start() if i + 1 < len(heads) else len(text)]
        secs = float(m.group("s"))
        near = min(queue, key=lambda e: abs(e["seconds_before"] - secs), default=None)
        if near is None or abs(near["seconds_before"] - secs) > period_s / 2:
            out.rejected.append(f"t-{secs:g}s: no queued decision then")
            continue
        parsed = parse_answer(body)
        if not parsed.ok:
            out.rejected.append(f"t-{secs:g}s: {parsed.error}")
            continue
        if near["frame_index"] in seen:
            out.rejected.append(f"t-{secs:g}s: a second answer for that decision")
            continue
        seen.add(near["frame_index"])
        if parsed.decision == near["decision"]:
            out.unchanged += 1
            continue
        out.corrections.append((near, parsed.decision, parsed.reasoning))
    if not out.corrections and not out.unchanged:
        out.failure, out.detail = "unparseable", "; ".join(out.rejected)[:300]
    return out


class SlowLLM:
    """Asks the endpoint for one reflection; never raises (a failure is a :class:`SlowAnswer` with ``failure``)."""

    def __init__(self, cfg: SlowLLMConfig):
        self.cfg = cfg
        self.client = LLMTeacher(LLMTeacherConfig(base_url=cfg.base_url, model=cfg.model, timeout_s=cfg.timeout_s,
                                                  max_retries=cfg.max_retries, max_tokens=cfg.max_tokens,
                                                  api_key_env=cfg.api_key_env, backoff_s=0.5, backoff_max_s=2.0))

    def reflect(self, messages: list[dict], queue: list[dict], period_s: float) -> SlowAnswer:
        try:
            raw, err = self.client.complete(messages)
        except Exception as e:  # a broken endpoint must not end the drive
            raw, err = None, f"{type(e).__name__}: {e}"
        if raw is None:
            return SlowAnswer(failure="error", detail=err or "no reply")
        return parse_reflection(raw, queue, period_s)


def corrected_experience(entry: dict, decision: str, reasoning: str, frame, source: str, episode_id: str,
                         accident_index: int, model: str) -> Experience:
    """One corrected experience from an endpoint's answer, shaped as the analytic reflection's."""
    exp = Experience(id=f"{entry['id']}#reflection",
                     source_ref=SourceRef(source, episode_id, frame.index, frame.timestamp_us),
                     description=entry["description"], ego_text=entry["ego_text"], reasoning=reasoning,
                     decision=decision, outcome="ok", origin="reflection", split="train",
                     ego_state=[float(v) for v in ego_state_vector(frame)], teacher={"name": "llm", "model": model},
                     extras={"reflection_of": entry["id"], "original_decision": entry["decision"],
                             "seconds_before_accident": entry["seconds_before"], "accident_frame_index": accident_index,
                             "reflection_source": "llm"})
    exp.validate()
    return exp
