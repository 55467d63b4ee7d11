"""Policies that drive the ego: the expert (IDM + MOBIL), the teacher (the slow system's rule table), a seeded
random one, and a scripted one for tests.

A policy is called once per decision step: ``policy(step, frame) -> decision`` with ``frame`` the
observation's :class:`~workbench.logs.schema.Frame` (what a closed-loop runner sees: ego, objects,
command, ``extras.speed_limit_mps``; no controls or meta-action yet). The decision is a meta-action
(``AC DC LCL LCR IDLE STOP``), :data:`~workbench.sim.highway.EXPERT`, or a
:class:`~workbench.sim.highway.ContinuousAction`. ``reset(seed)`` is called at the start of each episode.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from workbench.agent.rules import decide_frame
from workbench.errors import ConfigError
from workbench.logs.schema import META_ACTIONS

EXPERT = "EXPERT"  # same value as workbench.sim.highway.EXPERT (kept import-light here)


class Policy:
    name = "policy"

    def reset(self, seed: int) -> None:
        pass

    def __call__(self, step: int, frame: Any) -> Any:
        raise NotImplementedError


class ExpertPolicy(Policy):
    """highway-env's IDM (longitudinal) + MOBIL (lane changes) on the ego, with bounded acceleration."""

    name = "expert"

    def __call__(self, step: int, frame: Any) -> str:
        return EXPERT


class TeacherPolicy(Policy):
    """The teacher drives: each frame's meta-action is ``decide(frame)`` (a meta-action string, or an object
    with ``.action`` such as the rule table's ``Decision``), applied as a discrete meta-action (the ego's
    IDM does not step in: the teacher's mistakes become accidents). ``decide`` defaults to
    ``workbench.agent.rules.decide_frame``, imported on first use."""

    name = "teacher"

    def __init__(self, decide: Callable[[Any], Any] | None = None):
        self._decide = decide
        self.reasoning: str | None = None  # the last decision's ``.reasoning``, logged as ``extras.reasoning``

    def __call__(self, step: int, frame: Any) -> str:
        if self._decide is None:
            self._decide = _rule_table()
        out = self._decide(frame)
        action = getattr(out, "action", out)
        reasoning = getattr(out, "reasoning", None)
        self.reasoning = reasoning if isinstance(reasoning, str) else None
        if action not in META_ACTIONS:
            raise ValueError(f"teacher returned {action!r} for {getattr(frame, 'token', '?')}; "
                             f"expected one of {META_ACTIONS}")
        return str(action)


def _rule_table() -> Callable[[Any], Any]:
    return decide_frame


class RandomPolicy(Policy):
    """Uniformly random meta-actions from its own generator (seeded per episode: reproducible)."""

    name = "random"

    def __init__(self, actions: Sequence[str] = ("AC", "DC", "LCL", "LCR", "IDLE"), seed: int = 0):
        bad = [a for a in actions if a not in META_ACTIONS]
        if bad:
            raise ConfigError(f"RandomPolicy: unknown meta-action(s) {bad}; expected {META_ACTIONS}")
        self.actions = tuple(actions)
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 7])

    def __call__(self, step: int, frame: Any) -> str:
        return str(self.actions[int(self.rng.integers(len(self.actions)))])


class ScriptedPolicy(Policy):
    """A fixed list of decisions, one per step; after the list, ``then`` (default IDLE) forever."""

    name = "scripted"

    def __init__(self, decisions: Sequence[Any], then: Any = "IDLE"):
        self.decisions = list(decisions)
        self.then = then

    def __call__(self, step: int, frame: Any) -> Any:
        return self.decisions[step] if step < len(self.decisions) else self.then


POLICIES = {"expert": ExpertPolicy, "random": RandomPolicy, "teacher": TeacherPolicy}
MIX = ("expert", "teacher")  # ``--policy mix``


def policy_cycle(spec: str) -> list[str]:
    """The policies a collection cycles through: ``expert``, ``teacher``, ``random``, ``mix`` (= expert,teacher)
    or a comma list of those names."""
    names = [n.strip() for n in spec.split(",") if n.strip()]
    names = [m for n in names for m in (MIX if n == "mix" else (n,))]
    bad = [n for n in names if n not in POLICIES]
    if bad or not names:
        raise ConfigError(f"policy {spec!r}: unknown {bad or spec!r}; expected one of {sorted(POLICIES)}, 'mix' "
                          "or a comma list")
    return names


def make_policy(name: str) -> Policy:
    """A policy by name (``expert``, ``teacher`` or ``random``) for collection."""
    try:
        return POLICIES[name]()
    except KeyError:
        raise ConfigError(f"unknown policy {name!r}; expected one of {sorted(POLICIES)}") from None
