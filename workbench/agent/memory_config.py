"""Options of ``workbench build memory``: the bank builder's config with its few-shot and reflection
sections. One module that the bank, few-shot and reflection builders all import (none imports another's
config)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

from workbench.agent.labels import LabelConfig
from workbench.agent.prompts import LAYOUTS, Layout
from workbench.agent.rules import REASONING_STYLES
from workbench.agent.scene import CriticalObjectPolicy
from workbench.agent.teacher_llm import LLMTeacherConfig
from workbench.agent.teachers import AnalyticTeacherConfig
from workbench.agent.vocabulary import META_ACTIONS
from workbench.errors import ConfigError

TeacherName = Literal["analytic", "llm", "import"]
ExpertLabels = Literal["auto", "always", "never"]
TeacherMode = Literal["decide", "explain_expert"]
TEACHER_CHOICES = get_args(TeacherName)
EXPERT_LABEL_MODES = get_args(ExpertLabels)
TEACHER_MODES = get_args(TeacherMode)


@dataclass
class FewShotConfig:
    """Options of the SFT-example builder (``fewshot.*`` overrides of ``workbench build memory``)."""

    enabled: bool = False
    k: int = 3  # retrieved experiences per example
    key: Literal["auto", "tokens", "text", "ego"] = "auto"  # see retrieval.make_key
    tokens: str | None = None  # .npy of scene tokens aligned with bank.jsonl rows (for key=tokens/auto)
    backend: Literal["auto", "exact", "faiss"] = "auto"
    batch_size: int = 64  # text-embedding batch
    include_accidents: bool = False  # also make examples whose target decision led to an accident
    pool_splits: list[str] = field(default_factory=lambda: ["train"])  # exemplar sources (never the eval split)
    # prompt layout (agent.prompts.LAYOUTS): compact (short) | terse (compact with a one-line system prompt;
    # models trained from scratch) | paper (LeapAD's; Qwen recipes)
    layout: Layout = "compact"
    # Share of queries (all splits) whose prompt has no exemplars (k=0); the rest get k. The choice is a hash of
    # the query id (fewshot.zero_shot), so it is the same in every rebuild. A mix teaches a model both to use
    # exemplars and to decide without them (a model trained at k=0 only cannot read k>0 prompts).
    k_zero_share: float = 0.3
    # At most one exemplar per episode: consecutive frames of an episode are near copies, and three of them show
    # one experience three times.
    one_per_episode: bool = True
    # Every decision is at least this share of the training rows (train.jsonl): a rarer one's rows are repeated
    # the fewest whole times that lift it there (builders.memory.fewshot.class_repeats); 0 keeps the bank's
    # histogram. 0.03 is the memory quality check's minimum share of the training split.
    min_class_share: float = 0.03
    # Share of the k>0 training rows whose first exemplar is the query's own experience (the same scene and its
    # decision; a verified reflection correction always is): after reflection the runner retrieves the
    # correction of the very scene it is in, and a model that only ever saw other episodes' scenes does not take
    # it over (fewshot.same_scene). Validation rows never are.
    same_scene_share: float = 0.2
    # Share of those same-scene rows whose own memory carries the more cautious decision a reflection writes, and
    # which ask for it (fewshot.override_decision): rows where the memory, not D, decides. Off by default: the CPU
    # recipe trained with 0.5 did not learn to take such a memory over (docs/results.md).
    same_scene_override_share: float = 0.0

    def validate(self) -> None:
        if not 0.0 <= self.min_class_share <= 1.0 / len(META_ACTIONS):
            raise ConfigError(f"fewshot.min_class_share must be in [0, 1/{len(META_ACTIONS)}], got "
                              f"{self.min_class_share}")
        if not 0.0 <= self.k_zero_share <= 1.0:
            raise ConfigError(f"fewshot.k_zero_share must be in [0, 1], got {self.k_zero_share}")
        if not 0.0 <= self.same_scene_share <= 1.0:
            raise ConfigError(f"fewshot.same_scene_share must be in [0, 1], got {self.same_scene_share}")
        if not 0.0 <= self.same_scene_override_share <= 1.0:
            raise ConfigError("fewshot.same_scene_override_share must be in [0, 1], got "
                              f"{self.same_scene_override_share}")
        if self.layout not in LAYOUTS:
            raise ConfigError(f"fewshot.layout must be one of {list(LAYOUTS)}, got {self.layout!r}")
        if self.k < 0:
            raise ConfigError(f"fewshot.k must be >= 0, got {self.k}")
        if not self.pool_splits:
            raise ConfigError("fewshot.pool_splits must name at least one split (e.g. [train])")


@dataclass
class ReflectionConfig:
    """Options of the reflection builder (``reflection.*`` overrides of ``workbench build memory``)."""

    enabled: bool = False
    m: int = 10  # queue length (frames before the accident)
    hz: float = 1.0  # queue rate
    add_to_bank: bool = True  # put the corrected memories into bank.jsonl (origin=reflection)
    comfort_decel_mps2: float = 4.0
    margin_m: float = 2.0
    stop_distance_m: float = 8.0
    lane_half_width_m: float = 1.75
    follower_headway_s: float = 2.0  # a follower closer than its speed x this makes braking the wrong action
    max_brake_mps2: float = 6.0  # the deceleration bound a braking correction must stay within
    reasoning_key: str = "reasoning"  # frame.extras keys of the agent's own R / S
    decision_key: str = "decision"
    # replay: a correction is written only when a counterfactual replay of the episode (workbench.sim.replay)
    # avoids the accident; logs that cannot be replayed get none. physics: the constant-deceleration check on
    # the logged future alone (for logs without a simulator), each record marked unverified.
    verify: Literal["replay", "physics"] = "replay"
    replay_then: Literal["teacher", "expert", "hold"] = "teacher"  # who drives after the corrected decision
    replay_hold_s: float = 1.0  # the corrected decision is held this long (the reaction time) before ``then``
    replay_margin_s: float = 2.0  # the replay runs this long past the original crash time
    # tried in order after the physics' own proposal; AC is left out: a lesson to speed past a hazard is one
    # the fast system must not learn from a lucky replay
    replay_candidates: list[str] = field(default_factory=lambda: ["DC", "STOP", "LCL", "LCR", "IDLE"])

    def validate(self) -> None:
        if self.m < 1:
            raise ConfigError(f"reflection.m must be >= 1, got {self.m}")
        if self.hz <= 0:
            raise ConfigError(f"reflection.hz must be > 0, got {self.hz}")
        if self.replay_hold_s < 0 or self.replay_margin_s < 0:
            raise ConfigError("reflection.replay_hold_s and reflection.replay_margin_s must be >= 0")
        bad = [d for d in self.replay_candidates if d not in META_ACTIONS]
        if bad:
            raise ConfigError(f"reflection.replay_candidates: {bad} are not meta-actions {META_ACTIONS}")


def _memory_policy() -> CriticalObjectPolicy:
    # D is text only, so objects need no 2-D box (simulator logs often have none).
    return CriticalObjectPolicy(require_box_2d=False)


@dataclass
class MemoryConfig:
    """Options of ``workbench build memory`` (seconds, m/s)."""

    teacher: TeacherName = "analytic"
    analytic: AnalyticTeacherConfig = field(default_factory=AnalyticTeacherConfig)  # teacher=analytic's config
    llm: LLMTeacherConfig = field(default_factory=LLMTeacherConfig)  # teacher=llm's config (endpoint, model, ...)
    import_path: str | None = None  # teacher=import: the LeapAD memory file/folder to import
    expert_labels: ExpertLabels = "auto"  # auto: use the expert label where the log has controls/trajectory; always; never
    teacher_mode: TeacherMode = "decide"  # decide: S is the teacher's; explain_expert: S is the expert label, R explains it
    policy: CriticalObjectPolicy = field(default_factory=_memory_policy)
    labels: LabelConfig = field(default_factory=LabelConfig)
    description_key: str = "description"  # frame.extras key of a VLM's scene summary (preferred over templates)
    stride: int = 1  # keep every stride-th frame
    accident_horizon_s: float = 1.0  # a crash within this time after a frame makes its outcome "accident"
    seed: int = 0  # phrasing choice of the description templates
    batch_size: int = 32  # requests per teacher call
    workers: int = 1
    shard_size: int = 8  # episodes per shard (the unit of resumption)
    skip_bad: bool = False  # count a bad episode and go on instead of stopping
    # The build fails when the teacher fails on more than this share of frames (an unreachable endpoint must
    # not give a bank of decision-less records); 1.0 never fails.
    max_teacher_failure_share: float = 0.5
    overwrite: bool = False
    fewshot: FewShotConfig = field(default_factory=FewShotConfig)
    reflection: ReflectionConfig = field(default_factory=ReflectionConfig)
    # Also write the bank in LeapAD's layout (leapad/memory.json + memory.npy). LeapAD's rows are text
    # embeddings of the scene summary; without scene tokens we store all-MiniLM-L6-v2 embeddings of D.
    export_leapad: bool = False

    def validate(self) -> None:
        if self.teacher == "import" and not self.import_path:
            raise ConfigError("teacher=import needs import_path=FILE (a LeapAD memory file)")
        for name in ("stride", "batch_size", "workers", "shard_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.accident_horizon_s < 0:
            raise ConfigError(f"accident_horizon_s must be >= 0, got {self.accident_horizon_s}")
        if not 0.0 <= self.max_teacher_failure_share <= 1.0:
            raise ConfigError(f"max_teacher_failure_share must be in [0, 1], got {self.max_teacher_failure_share}")
        if self.analytic.reasoning not in REASONING_STYLES:
            raise ConfigError(f"analytic.reasoning={self.analytic.reasoning!r}: choose one of {REASONING_STYLES}")
        for sub in (self.policy, self.labels, self.fewshot, self.reflection):
            sub.validate()  # again here, for configs built in Python rather than from YAML
