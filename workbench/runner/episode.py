"""One closed-loop episode, step by step (:class:`EpisodeRun`), and episodes of one configuration driven side by
side in lockstep (:func:`run_lockstep`).

``EpisodeRun`` holds what one episode accumulates (the reflection queue, step rows, speeds, fallbacks, the
video): ``observation`` is what the agent decides on, :meth:`EpisodeRun.record` executes a decision and logs the
step, :meth:`EpisodeRun.finish` reflects after an accident and returns the result row. ``run_episode`` drives one
episode with that; ``run_lockstep`` drives several (each with its own simulator and agent state) and asks the fast
system for every active episode's decision in one batch (``FastSystem.decide_many``: one batched ``generate``
in-process, concurrent requests to an endpoint), which is how a GPU server or a CPU answers many prompts at a
fraction of the per-prompt cost. Greedy decoding gives the same decisions either way (tested).
"""

from __future__ import annotations

import time
from pathlib import Path

from workbench.runner.config import DriveConfig
from workbench.runner.reflect import FrameQueue, reflect
from workbench.runner.video import EpisodeVideo
from workbench.sim.policies import EXPERT

#: Episode ends that are a success when there was no accident: the step limit, the end of the road, and a stop
#: behind a wreck across the route with no way round (``sim.highway``); a deadlock is not.
SUCCESS_ENDS = ("max_steps", "road_end", "blocked", "")


def success(accident: bool, end: str | None) -> bool:
    """Whether an episode that ended with ``end`` (``Events.reason``; None: it was not stepped) succeeded."""
    return not accident and (end is None or end in SUCCESS_ENDS)


def scene_id(task: dict) -> str:
    return f"drive-{task['scenario']}-{task['seed']}"


def ev_label(decision: str) -> str:
    """The S a queued frame carries: the commanded meta-action (the expert's interval is labelled later)."""
    return "IDLE" if decision == EXPERT else decision


def _step_row(i: int, frame, out, ev, dt_sim: float) -> dict:
    lat = {k: round(v * 1000, 3) for k, v in {**out.latency_s, "simulate": dt_sim}.items()}
    return {"step": i, "frame": frame.token, "t_s": frame.timestamp_us / 1e6, "speed_mps": round(frame.ego.speed, 3),
            "description": out.description, "retrieved": [{"id": a, "similarity": s} for a, s in out.retrieved],
            "decision": out.decision, "reasoning": out.reasoning, "fallback": out.fallback,
            "fallback_detail": out.fallback_detail, "executed_label": ev.meta_action, "latency_ms": lat,
            "collision": ev.collision, "off_road": ev.off_road}


class EpisodeRun:
    """One episode in progress (module docstring)."""

    def __init__(self, env, agent, task: dict, cfg: DriveConfig, name: str, episode_id: str, bundle=None,
                 reflect_on: bool = False, memory_config=None, slow=None):
        self.env, self.agent, self.task, self.cfg, self.name, self.episode_id = env, agent, task, cfg, name, episode_id
        self.bundle, self.reflect_on, self.memory_config, self.slow = bundle, reflect_on, memory_config, slow
        # Frame ids seed D's sentence variants: they name the seed and scenario only, so every configuration (and
        # every run folder) sees the same wording of the same state; ``episode_id`` stays unique for reflection ids.
        self.observation = env.reset(task["seed"], episode_id=scene_id(task))
        agent.reset(task["seed"])
        self.queue = FrameQueue(cfg.queue_m, cfg.queue_hz, env.config.policy_hz)
        self.bank_size = agent.bank_size
        self.rows: list[dict] = []
        self.speeds: list[float] = []
        self.fallbacks: dict[str, int] = {}
        self.ev = None
        self.t_start = time.perf_counter()
        self.step_started = self.t_start
        self.video = EpisodeVideo(f"{name} seed {task['seed']}") if cfg.video != "off" else None

    @property
    def done(self) -> bool:
        return len(self.rows) >= self.cfg.steps or bool(self.ev and self.ev.done)

    def record(self, out, shared_s: float = 0.0) -> None:
        """Execute the decision ``out`` (a StepDecision for ``observation``) and log the step. ``shared_s``: time
        this step waited on work done for a whole batch, outside its own stages (lockstep)."""
        obs, frame = self.observation, self.observation.frame
        if self.video is not None:
            self.video.add(obs.image, frame.timestamp_us / 1e6, frame.ego.speed, out.decision, out.fallback,
                           [(a, s, d) for (a, s), d in zip(out.retrieved, out.retrieved_decisions or
                                                           [None] * len(out.retrieved), strict=True)])
        self.queue.push(frame, obs.image, ev_label(out.decision), out.reasoning, out.description)
        t0 = time.perf_counter()
        self.observation, self.ev = self.env.step(out.decision)
        dt_sim = time.perf_counter() - t0
        self.rows.append(_step_row(len(self.rows), frame, out, self.ev, dt_sim))
        self.speeds.append(frame.ego.speed)
        if out.fallback:
            self.fallbacks[out.fallback] = self.fallbacks.get(out.fallback, 0) + 1
        # The runner's own cost: the step's wall time less the encoder, the LLM and the simulator.
        models_s = dt_sim + shared_s + sum(out.latency_s.get(k, 0.0) for k in ("embed", "embed_text", "llm"))
        self.rows[-1]["latency_ms"]["overhead"] = round((time.perf_counter() - self.step_started - models_s) * 1000, 3)
        self.step_started = time.perf_counter()

    def finish(self) -> tuple[dict, list[dict]]:
        """Reflect after an accident (reflection-on configurations), write the video; (result row, step rows)."""
        ev, obs, cfg, task = self.ev, self.observation, self.cfg, self.task
        accident = bool(ev and (ev.collision or ev.off_road))
        refl = None
        if accident:
            self.queue.push(obs.frame, obs.image, "IDLE", None, "")
            if self.reflect_on and self.bundle is not None:
                refl = reflect(self.bundle, self.queue, self.episode_id, task["scenario"], self.memory_config,
                               cfg.queue_m, cfg.queue_hz, {"config": self.name, "episode_id": self.episode_id,
                                                           "seed": task["seed"]}, self.slow, env=self.env)
                if refl["appended"]:
                    self.agent.refresh()
        ok = success(accident, ev.reason if ev is not None else None)
        rows, steps = self.rows, len(self.rows)
        period_s = 1.0 / self.env.config.policy_hz
        lat_keys = sorted({k for r in rows for k in r["latency_ms"]})
        return {"key": f"{self.name}/{task['index']}", "config": self.name, "index": task["index"],
                "seed": task["seed"], "scenario": task["scenario"], "episode_id": self.episode_id,
                "end": ev.reason if ev else "", "success": ok, "video": self._video(ok, refl),
                "collisions": int(bool(ev and ev.collision)), "off_road": bool(ev and ev.off_road), "steps": steps,
                "distance_m": round(sum(self.speeds) * period_s, 2),
                "mean_speed_mps": round(sum(self.speeds) / steps, 3) if steps else 0.0,
                "fallbacks": sum(self.fallbacks.values()), "fallback_kinds": self.fallbacks,
                "bank_size": self.bank_size, "reflection": refl, "wall_s": round(time.perf_counter() - self.t_start, 3),
                "latency_ms": {k: round(sum(r["latency_ms"].get(k, 0.0) for r in rows) / steps, 3)
                               for k in lat_keys}}, rows

    def _video(self, success: bool, refl: dict | None) -> str | None:
        if self.video is None or not (self.cfg.video == "all" or not success):
            return None
        ev, f = self.ev, self.observation.frame  # the state the episode ended in (the collision itself)
        self.video.add(self.observation.image, f.timestamp_us / 1e6, f.ego.speed, "END", None, [])
        self.video.finish(ev.reason if ev else "", bool(ev and ev.collision), refl)
        tag = self.episode_id.rsplit(".", 1)[-1] if "." in self.episode_id else self.episode_id
        out = Path(self.cfg.out)
        written = self.video.write(out / "videos" / self.name / tag, self.env.config.policy_hz, self.cfg.video_format)
        return str(written.relative_to(out)) if written else None


def run_episode(env, agent, task: dict, cfg: DriveConfig, name: str, episode_id: str, bundle=None,
                reflect_on: bool = False, memory_config=None, slow=None) -> tuple[dict, list[dict]]:
    """One episode: (its result row, its step rows)."""
    run = EpisodeRun(env, agent, task, cfg, name, episode_id, bundle, reflect_on, memory_config, slow)
    while not run.done:
        run.record(agent.act(run.observation))
    return run.finish()


def run_lockstep(runs: list[EpisodeRun], fast_system) -> list[tuple[dict, list[dict]]]:
    """Drive ``runs`` (episodes of one configuration, each with its own env and agent) side by side: per step,
    every active episode's prompt goes to the fast system in one batch. Results in the order of ``runs``."""
    while active := [r for r in runs if not r.done]:
        prepared = [r.agent.prepare(r.observation) for r in active]
        t0 = time.perf_counter()
        answers = fast_system.decide_many([p.query for p in prepared], [p.exemplars for p in prepared])
        batch_s = time.perf_counter() - t0
        for r, p, a in zip(active, prepared, answers, strict=True):
            # the batch's LLM time is shared: each decision is charged its share, the rest is not overhead
            out = r.agent.conclude(p, a, llm_s=batch_s / len(active))
            r.record(out, shared_s=batch_s - batch_s / len(active))
    return [r.finish() for r in runs]
