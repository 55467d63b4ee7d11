"""Policies that drive the ego: the expert (IDM + MOBIL), the teacher (the slow system's rule table), a seeded
random one, and a scripted one for tests.

A policy is called once per decision step: ``policy(step, frame) -> decision`` with ``frame`` the
observation's :class:`~workbench.logs.schema.Frame` (what a closed-loop runner sees: ego, objects,
command, ``extras.speed_limit_mps``; no controls or meta-action yet). The decision is a meta-action
(``AC DC LCL LCR IDLE STOP``), :data:`~workbench.sim.highway.EXPERT`, or a
:class:`~workbench.sim.highway.ContinuousAction`. ``reset(seed)`` is called at the start of each episode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from workbench.agent.facts import STANDSTILL_MPS, facts_from_frame
from workbench.agent.rules import Manoeuvre, RuleConfig, decide
from workbench.errors import ConfigError
from workbench.logs.schema import META_ACTIONS
from workbench.sim import labels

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


#: Without the ego's lane-change state in the frame (``extras["lane_change"]``), a lane change the teacher decided
#: counts as under way for this long once the ego has reached the new lane: at 2 Hz the ego crosses the line
#: within the first interval, and settles within 0.2 m of the new centre 1-1.5 s after the decision under either
#: controller. The shorter end: a decision made too late would read as a second lane change.
LANE_CHANGE_S = 1.5


class TeacherPolicy(Policy):
    """The teacher drives: each frame's meta-action is the slow system's rule table, applied as a discrete
    meta-action (the ego's IDM does not step in: the teacher's mistakes become accidents).

    Default (no ``decide``): :func:`workbench.agent.rules.decide` with the :class:`Manoeuvre` this policy keeps,
    the same in collection and in ``workbench drive`` (``runner.agents.PolicyAgent``): a lane change or a STOP
    under way is carried through, and no lane change goes back within ``RuleConfig.lane_change_hold_s`` of the
    last. A lane change is under way while the frame says so (``extras["lane_change"]``, the ego's own state,
    when logged; else its target lane beside its lane), or, once the ego has reached the lane it changed to,
    for :data:`LANE_CHANGE_S` after the decision.

    ``decide(frame)``: any other decision function instead (a meta-action string, or an object with ``.action``
    and ``.reasoning``), called with the frame alone."""

    name = "teacher"

    def __init__(self, decide: Callable[[Any], Any] | None = None, cfg: RuleConfig | None = None):
        self._decide = decide
        self.cfg = cfg or RuleConfig()
        self.reasoning: str | None = None  # the last decision's ``.reasoning``, logged as ``extras.reasoning``
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._episode: tuple[str, float] | None = None  # (episode id, last frame time s)
        self._lc_side, self._lc_at_s, self._lc_from, self._lc_rule = 0, -math.inf, None, ""
        self._stop_rule = ""

    def manoeuvre(self, frame: Any) -> Manoeuvre:
        """What the ego is doing at ``frame``, from the frame and this policy's earlier decisions."""
        t_s = frame.timestamp_us / 1e6
        if self._episode is None or self._episode[0] != frame.episode_id or t_s < self._episode[1]:
            self.reset(0)  # a new episode that nobody announced
        self._episode = (frame.episode_id, t_s)
        since_s = t_s - self._lc_at_s
        return Manoeuvre(lane_change=self._lane_change(frame, since_s), lane_change_rule=self._lc_rule,
                         last_lane_change=self._lc_side, since_lane_change_s=since_s,
                         stopping_rule=self._stop_rule)

    def _lane_change(self, frame: Any, since_s: float) -> int:
        ex = frame.extras
        state = ex.get("lane_change")
        if isinstance(state, int) and not isinstance(state, bool):
            return state  # the ego's own (sim.ego.EgoVehicle.lane_change)
        lane, target = ex.get("lane_index"), ex.get("target_lane_index")
        if lane and target and (side := labels.lane_change_side(lane, target)):
            return side
        arrived = self._lc_from is not None and ex.get("lane_id") == self._lc_from + self._lc_side
        return self._lc_side if arrived and since_s < LANE_CHANGE_S else 0

    def __call__(self, step: int, frame: Any) -> str:
        if self._decide is not None:
            out = self._decide(frame)
        else:
            manoeuvre = self.manoeuvre(frame)
            out = decide(facts_from_frame(frame), self.cfg, manoeuvre=manoeuvre)
            self._remember(frame, out, manoeuvre)
        action = getattr(out, "action", out)
        reasoning = getattr(out, "reasoning", None)
        self.reasoning = reasoning if isinstance(reasoning, str) else None
        if action not in META_ACTIONS:
            raise ValueError(f"teacher returned {action!r} for {getattr(frame, 'token', '?')}; "
                             f"expected one of {META_ACTIONS}")
        return str(action)

    def _remember(self, frame: Any, out: Any, m: Manoeuvre) -> None:
        """Keep what a decision starts: a lane change (side, time, the lane it leaves, why) or a STOP."""
        self._stop_rule = out.traffic_rule if out.action == "STOP" and frame.ego.speed > STANDSTILL_MPS else ""
        side = {"LCL": -1, "LCR": 1}.get(out.action, 0)
        if side and m.lane_change != side:  # a new lane change, not the one under way
            self._lc_side, self._lc_at_s, self._lc_rule = side, frame.timestamp_us / 1e6, out.traffic_rule
            self._lc_from = frame.extras.get("lane_id")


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
