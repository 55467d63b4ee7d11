"""The agents one drive compares: each turns an observation into a :class:`StepDecision` with its stage latencies.

Every agent renders D first (so every step log and every reflection queue has it): the memory builder's own
``frame_request`` — the frame's ground truth through ``agent.facts_text.describe_facts``, with the bank's
description seed and object policy — i.e. exactly the D and ego text the bank's experiences carry. A VLM is
not used (the results say ``perception: ground_truth_templates``).

The fast agent then embeds the frame (the bundle's encoder), retrieves the top-k memories by cosine similarity
through the shared :class:`~workbench.agent.retrieval.Retriever` (scene token, or the text embedding of D),
and asks the fast system (:mod:`workbench.runner.fast`).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numpy as np

from workbench.agent.experiences import frame_request
from workbench.agent.memory import Experience, usable
from workbench.agent.retrieval import Retriever, TextEmbeddingKey, group_of, random_distinct
from workbench.logs.schema import ego_state_vector
from workbench.runner.config import AgentConfig
from workbench.sim.policies import Policy, make_policy


@dataclass
class StepDecision:
    decision: str  # a meta-action, or EXPERT
    description: str
    ego_text: str
    reasoning: str | None = None
    retrieved: list[tuple[str, float]] = field(default_factory=list)
    retrieved_decisions: list[str | None] = field(default_factory=list)  # the decision S of each retrieved memory
    fallback: str | None = None
    fallback_detail: str | None = None
    raw: str | None = None
    token: np.ndarray | None = None
    latency_s: dict[str, float] = field(default_factory=dict)


@dataclass
class Prepared:
    """A fast agent's step up to the LLM call (:meth:`FastAgent.prepare`)."""

    query: Experience
    exemplars: list[Experience]
    hits: list[tuple[Experience, float]]
    token: np.ndarray
    latency_s: dict[str, float]


class Perception:
    """D + ego text of a frame, as the memory builder writes them."""

    def __init__(self, memory_config):
        self.cfg = memory_config

    def __call__(self, frame) -> tuple[str, str]:
        req, _ = frame_request(frame, frame.token, self.cfg, None)
        return req.description, req.ego_text


class MemoryIndex:
    """The pool of usable experiences (a decision, outcome ok, no failed teacher) with one retrieval key:
    ``tokens``, ``text`` or ``random`` (k memories of k different episodes, drawn from ``rng``).
    ``memory_size``: a random subset of that many base-bank memories (seed 0, the same for every configuration;
    memories appended by reflection are all kept) — the memory-size ablation."""

    def __init__(self, bundle, key: str, include_appended: bool, text_key: TextEmbeddingKey | None = None,
                 memory_size: int | None = None):
        exps, tokens = bundle.memory(include_appended)
        keep = [i for i, e in enumerate(exps) if usable(e)]
        base = len(bundle.bank.experiences)
        if memory_size is not None and sum(i < base for i in keep) > memory_size:
            in_base = [i for i in keep if i < base]
            chosen = set(np.random.default_rng(0).choice(in_base, size=memory_size, replace=False).tolist())
            keep = [i for i in keep if i >= base or i in chosen]
        self.experiences = [exps[i] for i in keep]
        self.key = key
        self.text_key = text_key
        self.encode_s = 0.0
        if key in ("tokens", "random"):
            vecs = tokens[keep] if keep else np.zeros((0, tokens.shape[1]), np.float32)
        else:
            vecs = text_key.vectors(self.experiences) if keep else np.zeros((0, 384), np.float32)
        backend = "faiss" if bundle.index == "faiss" else "exact"
        self.retriever = Retriever(vecs, [group_of(e) for e in self.experiences], [e.id for e in self.experiences],
                                   backend=backend)

    def __len__(self) -> int:
        return len(self.experiences)

    def query(self, token: np.ndarray | None, description: str, k: int,
              rng: np.random.Generator | None = None) -> list[tuple[Experience, float]]:
        """Top-k (experience, cosine); ``encode_s`` is the time the text key's model took (a model call).
        ``rng``: what the random key draws from."""
        self.encode_s = 0.0
        if k == 0 or not self.experiences:
            return []
        if self.key == "random":
            rows = random_distinct([group_of(e) for e in self.experiences], k, rng or np.random.default_rng(0))
            norm = max(float(np.linalg.norm(token)), 1e-12)
            return [(self.experiences[j], float(self.retriever.pool[j] @ token / norm)) for j in rows]
        t0 = time.perf_counter()
        q = token[None] if self.key == "tokens" else self.text_key.encode([description])
        self.encode_s = time.perf_counter() - t0 if self.key == "text" else 0.0
        idx, sc = self.retriever.search(q, k, distinct_groups=True)  # one per episode, as the SFT examples
        return [(self.experiences[j], float(s)) for j, s in zip(idx[0], sc[0], strict=True) if j >= 0]


class Agent:
    name = "agent"
    uses_memory = False

    def __init__(self, perception: Perception):
        self.perception = perception

    def reset(self, seed: int) -> None:
        pass

    def refresh(self) -> None:
        """Re-read the memory (after reflection appended to it)."""

    @property
    def bank_size(self) -> int:
        return 0

    def act(self, obs) -> StepDecision:
        t0 = time.perf_counter()
        d, ego = self.perception(obs.frame)
        out = self._decide(obs, d, ego)
        out.latency_s["perceive"] = time.perf_counter() - t0 - sum(out.latency_s.values())
        return out

    def _decide(self, obs, d: str, ego: str) -> StepDecision:
        raise NotImplementedError


class PolicyAgent(Agent):
    """A collection policy (``sim.policies``: expert, teacher, random) driving the loop: the same drivers that
    ``workbench collect`` records, so a baseline here is the one the bank's episodes were recorded with."""

    def __init__(self, perception: Perception, policy: Policy):
        super().__init__(perception)
        self.policy, self.name, self.step = policy, policy.name, 0

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        self.step = 0

    def _decide(self, obs, d, ego):
        t0 = time.perf_counter()
        action = self.policy(self.step, obs.frame)
        self.step += 1
        return StepDecision(action, d, ego, reasoning=getattr(self.policy, "reasoning", None),
                            latency_s={"decide": time.perf_counter() - t0})


class FastAgent(Agent):
    """Scene token -> top-k memories -> fast LLM (module docstring)."""

    name = "fast"
    uses_memory = True

    def __init__(self, perception: Perception, bundle, fast_system, k: int, key: str, include_appended: bool,
                 memory_size: int | None = None):
        super().__init__(perception)
        self.bundle, self.fast, self.k, self.key, self.include_appended = bundle, fast_system, k, key, include_appended
        self.text_key = TextEmbeddingKey() if key == "text" else None
        self.memory_size = memory_size
        self.index = MemoryIndex(bundle, key, include_appended, self.text_key, memory_size)
        self.previous: tuple | None = None  # (image, ego state) of the last frame, for a temporal encoder
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.previous = None
        self.rng = np.random.default_rng(seed)  # random memories: reproducible per episode

    def refresh(self) -> None:
        self.index = MemoryIndex(self.bundle, self.key, self.include_appended, self.text_key, self.memory_size)

    def fork(self) -> FastAgent:
        """An agent for another episode driven alongside (lockstep): its own frame history and random draws, the
        same memory index, encoder and fast system."""
        twin = copy.copy(self)
        twin.previous, twin.rng = None, np.random.default_rng(0)
        return twin

    @property
    def bank_size(self) -> int:
        return len(self.index)

    def prepare(self, obs) -> Prepared:
        """D, scene token and the top-k memories of ``obs``: everything but the LLM's answer."""
        t0 = time.perf_counter()
        d, ego = self.perception(obs.frame)
        t1 = time.perf_counter()
        ego_vec = ego_state_vector(obs.frame)
        prev_image, prev_ego = self.previous or (obs.image, ego_vec)  # an episode's first frame is its own previous
        token = self.bundle.embedder.embed([obs.image], ego_vec, prev_views=[prev_image], prev_ego=prev_ego)
        self.previous = (obs.image, ego_vec)
        t2 = time.perf_counter()
        hits = self.index.query(token, d, self.k, self.rng)
        t3 = time.perf_counter()
        query = Experience(id=obs.frame.token, source_ref=None, description=d, ego_text=ego, reasoning="",
                           decision=None)
        enc = self.index.encode_s
        lat = {"perceive": t1 - t0, "embed": t2 - t1, "retrieve": t3 - t2 - enc}
        if self.key == "text":
            lat["embed_text"] = enc  # all-MiniLM-L6-v2 on D: a model call, like the encoder
        return Prepared(query, [e for e, _ in hits], hits, token, lat)

    def conclude(self, p: Prepared, ans, llm_s: float | None = None) -> StepDecision:
        """The StepDecision of a prepared step and the fast system's answer (``llm_s``: the LLM time charged to
        this decision, default the answer's own)."""
        return StepDecision(ans.decision, p.query.description, p.query.ego_text, reasoning=ans.reasoning,
                            retrieved=[(e.id, round(s, 5)) for e, s in p.hits],
                            retrieved_decisions=[e.decision for e, _ in p.hits], fallback=ans.fallback,
                            fallback_detail=ans.detail, raw=ans.raw, token=p.token,
                            latency_s={**p.latency_s, "llm": ans.latency_s if llm_s is None else llm_s})

    def act(self, obs) -> StepDecision:
        p = self.prepare(obs)
        t0 = time.perf_counter()
        ans = self.fast.decide(p.query, p.exemplars)
        out = self.conclude(p, ans)
        out.latency_s["prompt"] = time.perf_counter() - t0 - ans.latency_s
        return out

    def _decide(self, obs, d, ego):  # act() is overridden: D is rendered in prepare()
        raise NotImplementedError


def make_agent(cfg: AgentConfig, perception: Perception, bundle=None, fast_system=None, k: int = 3) -> Agent:
    if cfg.policy != "fast":
        return PolicyAgent(perception, make_policy(cfg.policy))
    return FastAgent(perception, bundle, fast_system, cfg.k if cfg.k is not None else k, cfg.key, cfg.reflection,
                     cfg.memory_size)
