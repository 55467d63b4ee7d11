"""The experience record of the memory bank.

On disk a bank is a folder: ``bank.jsonl`` (one :class:`Experience` per line), ``tokens.npy``
(float32 [N, D], row ``token_index`` of each experience, optional), ``stats.json`` and ``config.yaml``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from workbench.errors import LogError
from workbench.logs.schema import META_ACTIONS

OUTCOMES = ("ok", "accident")
#: Where an experience's R/S came from.
ORIGINS = ("expert", "analytic", "llm", "import", "reflection")


@dataclass
class SourceRef:
    """The log frame an experience was made from."""

    source: str
    episode_id: str
    frame_index: int
    timestamp_us: int


@dataclass
class Experience:
    id: str
    source_ref: SourceRef | None
    description: str  # D: the scene summary (VLM output, or rendered from ground-truth objects)
    ego_text: str  # "Your current speed is X m/s ..., navigation: ..."
    reasoning: str  # R
    decision: str | None  # S, one of META_ACTIONS; None only when a teacher failed
    outcome: str = "ok"  # one of OUTCOMES
    origin: str = "analytic"  # one of ORIGINS
    split: str = "train"
    ego_state: list[float] = field(default_factory=list)  # the 9-value ego_state_vector
    token_index: int | None = None  # row in tokens.npy
    teacher: dict[str, Any] = field(default_factory=dict)  # e.g. {"name": "llm", "failed": true, "raw": "..."}
    extras: dict[str, Any] = field(default_factory=dict)
    expert_action: str | None = None  # the expert's own meta-action (simulator expert, trajectory label), when known

    def validate(self) -> None:
        if self.decision is not None and self.decision not in META_ACTIONS:
            raise LogError(f"decision {self.decision!r} is not one of {META_ACTIONS}", record=self.id, field="decision")
        if self.outcome not in OUTCOMES:
            raise LogError(f"outcome {self.outcome!r} is not one of {OUTCOMES}", record=self.id, field="outcome")
        if self.origin not in ORIGINS:
            raise LogError(f"origin {self.origin!r} is not one of {ORIGINS}", record=self.id, field="origin")
        if self.expert_action is not None and self.expert_action not in META_ACTIONS:
            raise LogError(f"expert_action {self.expert_action!r} is not one of {META_ACTIONS}", record=self.id,
                           field="expert_action")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Experience:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise LogError(f"unknown key(s) {unknown} in experience", record=d.get("id"), field=unknown[0])
        d = dict(d)
        if d.get("source_ref") is not None:
            d["source_ref"] = SourceRef(**d["source_ref"])
        exp = cls(**d)
        exp.validate()
        return exp

    def answer_text(self) -> str:
        """The assistant turn used for SFT and by LeapAD: ``## Reasoning\\n…\\n## Decision\\n<ACTION>``."""
        return f"## Reasoning\n{self.reasoning}\n## Decision\n{self.decision}"
