"""Counterfactual replay of a simulated episode: what would have happened had one decision been different.

highway-env is deterministic given the episode seed, the simulator settings and the ego's actions. A replay
resets a :class:`~workbench.sim.env.ClosedLoopEnv` (the interface the collector and the runner drive) with the
episode's seed and applies the logged action of every frame (``extras.decision``: a meta-action, ``EXPERT`` or
``{"steer", "acceleration"}``) up to a chosen frame, substitutes a decision there, holds it for the reaction
time (``hold_s``) and then hands the ego to a stated policy (``then``: the teacher, the expert, or ``hold``:
the substituted decision to the end), until the original crash time plus ``margin_s``. It observes every frame,
as the recorder does, so the objects' track ids are the log's; while it follows the log it checks that the ego
pose is the logged one, so a replay that does not reproduce its log says where it parted (``diverged_at``).

Holding a decision repeats it, except that a lane change is made once and then followed through (``IDLE``):
a second ``LCL`` would pick the lane beyond. The ``then`` policy is shown every frame the ego drives as logged
(the logged decision executed there, the substituted one included when it is the logged one), so that a policy
with a memory (the teacher's lane change under way, its hold on reversing one, a STOP carried through) takes
over as the logged policy would have; that holds while its own decisions there are the logged ones, and a policy
that would have decided otherwise (the log is another policy's) starts fresh at the hand-over.
:class:`Verifier` answers for another hold time or ``then`` as well (a robustness check asks for them).

What a native log must hold (``record_episode`` writes it): ``episode.json`` extras ``seed``, ``scenario``,
``params`` (checked against the parameters the seed draws) and each frame's ``extras.decision``; the
collection's ``collect_config.yaml`` (the simulator settings, ``steps`` included: the episode parameters are
drawn with it) next to the episode folders.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from workbench.agent.reflection_actions import collision_object
from workbench.config import load_config
from workbench.logs.schema import Episode, Frame
from workbench.sim.env import ClosedLoopEnv
from workbench.sim.fingerprint import fingerprint_mismatch, recorded_fingerprint
from workbench.sim.highway import ContinuousAction, SimConfig
from workbench.sim.policies import make_policy
from workbench.sim.presets import SCENARIO_PRESETS
from workbench.sim.recorder import CONFIG_FILE, CollectConfig

THEN_POLICIES = ("teacher", "expert", "hold")
POSE_TOLERANCE_M = 1e-6  # a replay that follows the log reproduces the logged pose to float precision


@dataclass
class ReplaySource:
    """What a replay needs of one episode. ``decisions`` and ``poses`` map frame index -> the logged action /
    the logged ego (x, y) in m; ``params`` the logged episode parameters (None: not checked)."""

    sim: SimConfig
    seed: int
    episode_id: str
    decisions: dict[int, Any]
    crash_index: int | None = None
    poses: dict[int, tuple[float, float]] = field(default_factory=dict)
    params: dict | None = None
    code_differs: str | None = None  # fingerprint_mismatch of the simulator code the collection records


@dataclass
class ReplayOutcome:
    collided: bool
    crash_index: int | None  # the frame whose observation first shows the ego crashed
    min_gap_m: float | None  # least box clearance (m) to the watched track (else any object) over the replay
    frames: int  # decision steps simulated
    end: str  # collision | off_road | road_end | deadlock | blocked | horizon
    diverged_at: int | None = None  # first frame whose ego pose differs from the log while following it
    error: str | None = None  # why the replay could not run (then nothing else is meaningful)

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["min_gap_m"] is not None:
            d["min_gap_m"] = round(d["min_gap_m"], 2)
        return d


def logged_action(value: Any) -> Any:
    """The env action of a logged ``extras.decision``."""
    if isinstance(value, dict):
        return ContinuousAction(float(value["steer"]), float(value["acceleration"]))
    return value


def source_from_episode(ep: Episode, sim: SimConfig) -> ReplaySource:
    """The replay source of a recorded episode (``sim``: the collection's settings for its scenario)."""
    crash = next((f.index for f in ep.frames if f.crashed), None)
    decisions = {f.index: logged_action(f.extras["decision"]) for f in ep.frames if "decision" in f.extras}
    poses = {f.index: (float(f.ego.position[0]), float(f.ego.position[1])) for f in ep.frames}
    return ReplaySource(sim=sim, seed=int(ep.extras["seed"]), episode_id=ep.episode_id, decisions=decisions,
                        crash_index=crash, poses=poses, params=ep.extras.get("params"))


def collection_sim_config(ep_dir: str | Path, scenario: str) -> SimConfig | None:
    """The simulator settings of the collection an episode folder belongs to (its ``collect_config.yaml``,
    beside the episode folders or in the folder itself), for ``scenario``; None when there is none."""
    ep_dir = Path(ep_dir)
    for d in (ep_dir.parent, ep_dir):
        if (d / CONFIG_FILE).exists():
            return load_config(CollectConfig, d / CONFIG_FILE).sim_config(scenario)
    return None


def why_not_replayable(ep: Episode) -> str | None:
    """None when ``ep`` carries what a replay needs (module docstring), else what is missing."""
    if ep.source != "highway":
        return f"source {ep.source!r} is not the simulator"
    missing = [k for k in ("seed", "scenario") if k not in ep.extras]
    if missing:
        return f"episode extras lack {missing}"
    crash = next((i for i, f in enumerate(ep.frames) if f.crashed), len(ep.frames))
    holes = [f.index for f in ep.frames[:crash] if "decision" not in f.extras]
    if holes:
        return f"frames {holes[:5]} lack extras.decision"
    return None


def _clearance_m(frame: Frame, track_id: str | None) -> float | None:
    """Least box-to-box clearance (m) between the ego (4.8 x 2.0 m, as the scene's boxes) and ``track_id``
    (None: any object) in ``frame``, from the boxes in the ego frame."""
    best = None
    for o in frame.objects:
        if o.box is None or (track_id is not None and o.track_id != track_id):
            continue
        dx = max(abs(o.box.center[0]) - o.box.size[0] / 2 - 2.4, 0.0)
        dy = max(abs(o.box.center[1]) - o.box.size[1] / 2 - 1.0, 0.0)
        gap = math.hypot(dx, dy)
        best = gap if best is None else min(best, gap)
    return best


def _held(decision: Any) -> Any:
    """The action that holds ``decision`` on the next step (a lane change is made once)."""
    return "IDLE" if decision in ("LCL", "LCR") else decision


def replay(src: ReplaySource, at: int | None = None, decision: Any = None, *, then: str = "teacher",
           hold_s: float = 1.0, margin_s: float = 2.0, watch: str | None = None,
           env: ClosedLoopEnv | None = None) -> ReplayOutcome:
    """Replay ``src`` with ``decision`` at frame ``at`` (None: the logged decisions only; module docstring).

    Frames after the last logged decision are driven by ``then``. ``watch``: the track whose gap is measured
    (the collision object). ``env``: a :class:`ClosedLoopEnv` of ``src.sim`` to reuse (it is reset here).
    """
    if then not in THEN_POLICIES:
        raise ValueError(f"then={then!r}: expected one of {THEN_POLICIES}")
    own = env is None
    env = env if env is not None else ClosedLoopEnv(config=src.sim)
    try:
        return _run(env, src, at, decision, then, hold_s, margin_s, watch)
    finally:
        if own:
            env.close()


def _run(env: ClosedLoopEnv, src: ReplaySource, at: int | None, decision: Any, then: str, hold_s: float,
         margin_s: float, watch: str | None) -> ReplayOutcome:
    hz = env.config.policy_hz
    obs = env.reset(src.seed, episode_id=src.episode_id)
    if src.params is not None and json.loads(json.dumps(asdict(env.sim.params))) != src.params:
        return ReplayOutcome(False, None, None, 0, "", error="the seed draws other episode parameters than logged "
                                                             "(other simulator settings?)")
    follower = None if then == "hold" else make_policy(then)
    if follower is not None:
        follower.reset(src.seed)
    # The follower is shown the frames while the ego drives as logged (module docstring), so that a policy with
    # a memory takes over as the logged policy would have; on a log of another policy it starts fresh instead.
    memory, fresh, on_log = follower is not None, False, True
    last_logged = max(src.decisions, default=-1)
    end_at = (src.crash_index if src.crash_index is not None else last_logged + 1) + max(0, round(margin_s * hz))
    hold_steps = max(1, round(hold_s * hz))
    gap, diverged, end, crash = None, None, "horizon", None
    i = 0
    while i <= end_at:
        frame = obs.frame
        following_log = at is None or i < at
        if following_log and diverged is None and i in src.poses:
            x, y = src.poses[i]
            if math.hypot(frame.ego.position[0] - x, frame.ego.position[1] - y) > POSE_TOLERANCE_M:
                diverged = i
        g = _clearance_m(frame, watch)
        gap = g if gap is None or (g is not None and g < gap) else gap
        if frame.crashed or frame.off_road:
            end, crash = ("collision" if frame.crashed else "off_road"), i
            break
        if i == end_at:
            break
        driving = False
        if at is not None and i == at:
            action = decision
        elif at is not None and at < i < at + hold_steps:
            action = _held(decision)
        elif following_log and i in src.decisions:
            action = src.decisions[i]
        else:
            driving = True
            if fresh:
                follower.reset(src.seed)
                fresh = False
            action = (_held(decision) if decision is not None else "IDLE") if follower is None else follower(i, frame)
        on_log = on_log and not driving and i in src.decisions and _same(action, src.decisions[i])
        if memory and on_log:
            memory = _same(follower(i, frame), action)
            fresh = not memory
        _, ev = env.step(action, observe=False)
        i += 1
        if ev.record.end_reason:
            end = ev.record.end_reason
            obs = env.observe()
            gap = _min(gap, _clearance_m(obs.frame, watch))
            break
        obs = env.observe()
    return ReplayOutcome(collided=end == "collision", crash_index=crash, min_gap_m=gap, frames=i, end=end,
                         diverged_at=diverged)


def _same(a: Any, b: Any) -> bool:
    """Whether two env actions are the same decision (a meta-action or EXPERT; a continuous one never is)."""
    return isinstance(a, str) and a == b


def _min(a: float | None, b: float | None) -> float | None:
    return b if a is None else a if b is None else min(a, b)


class Verifier:
    """``verify(frame_index, decision) -> dict`` for :func:`workbench.agent.reflection.reflect_episode`: the
    outcome (:meth:`ReplayOutcome.to_dict`) of replaying ``src`` with ``decision`` at that frame (None: the
    logged one), then ``then``; results are cached, and one environment serves every replay.

    :attr:`baseline` is the plain replay of the log: a verifier whose baseline does not reproduce the logged
    crash (``reproduced`` False) answers every question with an ``error``, so nothing is verified by it.
    """

    def __init__(self, src: ReplaySource, *, then: str = "teacher", hold_s: float = 1.0, margin_s: float = 2.0,
                 watch: str | None = None, env: ClosedLoopEnv | None = None):
        self.src, self.then, self.hold_s, self.margin_s, self.watch = src, then, hold_s, margin_s, watch
        self._own = env is None
        self.env = env if env is not None else ClosedLoopEnv(config=src.sim)
        self._cache: dict[tuple[int | None, Any], dict] = {}
        self.replays = 0
        base = self._replay(None, None)
        self.baseline = base
        self.reproduced = (base["error"] is None and base["diverged_at"] is None
                           and base["crash_index"] == src.crash_index and base["collided"] == (src.crash_index is not None))

    def _replay(self, at: int | None, decision: Any, then: str | None = None, hold_s: float | None = None) -> dict:
        then = self.then if then is None else then
        hold_s = self.hold_s if hold_s is None else hold_s
        key = (at, repr(decision), then, hold_s)
        if key not in self._cache:
            out = replay(self.src, at, decision, then=then, hold_s=hold_s, margin_s=self.margin_s,
                         watch=self.watch, env=self.env)
            self.replays += 1
            self._cache[key] = out.to_dict()
        return self._cache[key]

    def __call__(self, frame_index: int, decision: str | None, *, then: str | None = None,
                 hold_s: float | None = None) -> dict:
        """The outcome with ``decision`` at ``frame_index`` (None: the logged one); ``then`` / ``hold_s``: another
        continuation than the verifier's own (a robustness check asks for one)."""
        if not self.reproduced:
            b = self.baseline
            why = b["error"] or (f"the replay parts from the log at frame {b['diverged_at']}" if b["diverged_at"]
                                 is not None else f"the replay ends in {b['end']} at frame {b['crash_index']}, the "
                                                  f"log crashes at frame {self.src.crash_index}")
            why += f"; {self.src.code_differs}" if self.src.code_differs else ""
            return {**b, "error": f"no verification: {why}"}
        logged = self.src.decisions.get(frame_index)
        action = logged if decision is None else decision
        then = self.then if then is None else then
        hold_s = self.hold_s if hold_s is None else hold_s
        return {**self._replay(frame_index, action, then, hold_s),
                "decision": action if isinstance(action, str) else repr(action), "then": then, "hold_s": hold_s}

    def close(self) -> None:
        if self._own:
            self.env.close()

    def __enter__(self) -> Verifier:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def verifier_for_episode(ep: Episode, ep_dir: str | Path | None, sim: SimConfig | None = None,
                         **kwargs: Any) -> tuple[Verifier | None, str | None]:
    """(a :class:`Verifier` of a recorded episode, None) or (None, why it cannot be replayed). ``sim``: the
    collection's settings, else read from the ``collect_config.yaml`` beside ``ep_dir``."""
    why = why_not_replayable(ep)
    if why is not None:
        return None, why
    scenario = str(ep.extras["scenario"])
    # a preset's episode (``dilu``: map_name) runs the preset's settings on its scenario's road
    name = ep.map_name if ep.map_name in SCENARIO_PRESETS else scenario
    sim = replace(sim, scenario=scenario) if sim is not None else (
        collection_sim_config(ep_dir, name) if ep_dir is not None else None)
    if sim is None:
        return None, f"no {CONFIG_FILE} beside the episode (the collection's simulator settings)"
    src = source_from_episode(ep, sim)
    src.code_differs = fingerprint_mismatch(recorded_fingerprint(ep_dir)) if ep_dir is not None else None
    if "watch" not in kwargs and src.crash_index is not None:  # the gap that matters is the one to what was hit
        hit = collision_object(next(f for f in ep.frames if f.index == src.crash_index))
        kwargs["watch"] = None if hit is None else hit.track_id
    return Verifier(src, **kwargs), None


Verify = Callable[..., dict]  # verify(frame_index, decision, *, then=None, hold_s=None) -> outcome
